"""What the two CLIs (`experiments.run`, `experiments.ablation`) share: tyro parsing
that reports a config's refusal as one line (`cli`, `Rejected`, `qualify`), the pre-scan
of an option that picks the defaults (`prescan`), and one line per error (`error_text`)."""

from __future__ import annotations

import contextlib
import inspect


def prescan(argv, flag, valid, default):
    """The value of ``--flag`` in argv if valid (tyro reports invalid ones)."""
    for i, arg in enumerate(argv):
        if arg == f"--{flag}" and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(f"--{flag}="):
            value = arg.split("=", 1)[1]
        else:
            continue
        return value if valid is None or value in valid else default
    return default


class Rejected(Exception):
    """A config dataclass refused its values while tyro built it (carries the message)."""


def cli(argv, default, description: str):
    """``tyro.cli`` of ``type(default)`` (``description`` heads ``--help``) where a
    ValueError of a ``__post_init__`` becomes `Rejected`.

    tyro prints such errors in a box and exits; its parse-error hook (tyro._errors,
    private, present in tyro 1.0) lets us report them as one line instead. Without the
    hook tyro's box is printed (still exit 2).
    """
    import tyro

    try:
        from tyro import _errors

        on_parse_error, failure = _errors.on_parse_error, _errors.InstantiationFailure
    except (ImportError, AttributeError):  # another tyro: its own error box
        with _dedented_field_docstrings():
            return tyro.cli(type(default), default=default, args=argv,
                            description=description)

    def hook(event):
        if isinstance(event, failure):
            raise Rejected(event.message)

    with on_parse_error(hook), _dedented_field_docstrings():
        return tyro.cli(type(default), default=default, args=argv, description=description)


@contextlib.contextmanager
def _dedented_field_docstrings():
    """While tyro builds the CLI, field docstrings reach it dedented, so that ``--help``
    rewraps each one as a paragraph at the terminal's width.

    tyro (1.0.17) takes a field's docstring from ``docstring_parser.parse_from_object``,
    which keeps the source's indentation on continuation lines, and joins single line
    breaks only before a letter, so each source line became a help line (ragged at 80
    columns). `inspect.cleandoc` on each description restores what tyro expects. A line
    break before a non-letter tyro keeps (for lists), so a continuation line of a
    field's help starts with a letter.
    """
    import docstring_parser

    parse = docstring_parser.parse_from_object

    def parse_dedented(obj):
        parsed = parse(obj)
        for param in parsed.params:
            if param.description:
                param.description = inspect.cleandoc(param.description)
        return parsed

    docstring_parser.parse_from_object = parse_dedented
    try:
        yield
    finally:
        docstring_parser.parse_from_object = parse


def qualify(message: str, argv) -> str:
    """``dqn.learning_rate must ...`` -> ``dyna.dqn.learning_rate must ...`` when exactly
    one option in argv sets a field of that name (a config does not know where it sits)."""
    name = message.split(" ", 1)[0]
    if "." not in name:
        return message
    options = {a[2:].split("=", 1)[0].replace("-", "_") for a in argv if a.startswith("--")}
    matches = sorted(o for o in options if o.endswith("." + name))
    return matches[0] + message[len(name):] if len(matches) == 1 else message


def error_text(e: BaseException) -> str:
    """One line for an error (an OSError's strerror already names its file)."""
    text = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
    if isinstance(e, OSError) and e.filename and e.filename not in text:
        text = f"{e.filename}: {text}"
    return " ".join(text.split())
