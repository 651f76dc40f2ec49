"""What the CLIs (`experiments.run`, `experiments.ablation`, `experiments.screen`, the
probe's `tools.meta_probe`) share: tyro parsing that reports a config's refusal as one
line (`cli`, `Rejected`, `qualify`), the pre-scan of an option that picks the defaults
(`prescan`), one line per error (`error_text`), the one map from an error to the exit
status (`exit_status`, and `run_stages` around a CLI's stages, with the persistent
compilation cache), and the line and exit status of an interrupted command
(`interrupted`)."""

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
    """``tyro.cli`` of ``type(default)`` (``description`` heads ``--help``) where every
    refusal of the input becomes `Rejected`, one line naming the option: a ValueError
    of a ``__post_init__`` (its message), a value that does not parse as the option's
    type (`refusal`: ``--meta.batch-size expects an integer, got '3.5'``), a bad choice,
    a missing value, an unrecognized option.

    tyro prints such errors in a box and exits; its parse-error hook (tyro._errors,
    private, present in tyro 1.0) lets us report them as one line instead. Without the
    hook tyro's box is printed (still exit 2).
    """
    import tyro

    try:
        from tyro import _errors

        on_parse_error = _errors.on_parse_error
    except (ImportError, AttributeError):  # another tyro: its own error box
        with _dedented_field_docstrings():
            return tyro.cli(type(default), default=default, args=argv,
                            description=description)

    def hook(event):
        message = refusal(event, argv)
        if message is not None:
            raise Rejected(message)

    with on_parse_error(hook), _dedented_field_docstrings():
        return tyro.cli(type(default), default=default, args=argv, description=description)


def refusal(event, argv) -> str | None:
    """One line for a tyro parse-error event (tyro._errors), naming the option and what
    it expects; None for an event of a kind not known here (tyro's own box then).

    A value that does not parse (an ``InstantiationFailure`` tied to an argument):
    ``--seed expects an integer, got 'abc'``; the values given are read back from
    ``argv``. A ``__post_init__`` refusal (not tied to an argument) keeps its message.
    """
    from tyro import _errors

    if isinstance(event, _errors.InstantiationFailure):
        if event.argument is None:
            return event.message
        flag = _flag(event.argument)
        given = _given(argv, flag)
        got = repr(" ".join(given)) if given is not None else event.message
        return f"{flag} expects {_expects_of(event.argument)}, got {got}"
    if isinstance(event, _errors.InvalidChoice):
        return (f"{_flag(event.argument)} expects {_expects_of(event.argument)}, got "
                f"{event.value!r}")
    if isinstance(event, _errors.BadValue):
        flag = _flag(event.argument)
        if event.reason == "too_few_values":
            return f"{flag} expects {_expects_of(event.argument)}, got no value"
        return f"{flag} takes no value, got {event.offending_value!r}"
    if isinstance(event, _errors.UnrecognizedArgs):
        values = [t for t in event.tokens if not t.startswith("-")]
        return (f"unrecognized argument{'s' if len(event.tokens) > 1 else ''}: "
                f"{' '.join(event.tokens)} (--help lists the options"
                + ("; a flag such as --no-progress takes no value)" if values else ")"))
    return None


def _flag(argument) -> str:
    """The option's spelling (``--dyna.total-steps``)."""
    return argument.lowered.name_or_flags[0]


def _given(argv, flag) -> list[str] | None:
    """The values the last ``flag`` in argv was given (tokens up to the next option, or
    the part after ``=``); None if it is not there. ``_`` and ``-`` are one in names."""
    def name(token):
        return token.split("=", 1)[0].replace("_", "-")

    found = None
    for i, token in enumerate(argv):
        if token.startswith("--") and name(token) == flag:
            if "=" in token:
                found = [token.split("=", 1)[1]]
            else:
                found = []
                for value in argv[i + 1:]:
                    if value.startswith("--"):
                        break
                    found.append(value)
    return found


_WORDS = {int: ("an integer", "integers"), float: ("a number", "numbers"),
          str: ("a string", "strings")}


def _expects_of(argument) -> str:
    """What the option takes, in words (the metavar where its type is not one of ours)."""
    field = argument.field
    return _expects(getattr(field, "type_stripped", field.type)) or argument.lowered.metavar


def _expects(kind, plural: bool = False) -> str | None:
    """A value of the annotation ``kind`` in words (``"an integer"``; ``plural``:
    ``"integers"``), None for a kind not described here."""
    import types
    import typing

    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if kind in _WORDS:
        return _WORDS[kind][plural]
    if origin is typing.Literal:
        return ("values among " if plural else "one of ") + ", ".join(map(str, args))
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        each = _expects(args[0], plural=True)
        return f"{each} (space-separated)" if each else None
    if origin in (typing.Union, types.UnionType):
        parts = [_expects(a, plural) for a in args if a is not type(None)]
        return None if None in parts else " or ".join(parts)
    return None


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


INTERRUPTED = 130  # the exit status of a command stopped by Ctrl-C


def interrupted() -> int:
    """Say on stderr that a resumable command was interrupted (every finished batch is
    saved) and return its exit status, `INTERRUPTED`."""
    import sys

    print("\ninterrupted: every finished batch is saved; rerun the same command to resume",
          file=sys.stderr)
    return INTERRUPTED


def error_text(e: BaseException) -> str:
    """One line for an error (an OSError's strerror already names its file)."""
    text = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
    if isinstance(e, OSError) and e.filename and e.filename not in text:
        text = f"{e.filename}: {text}"
    return " ".join(text.split())


def exit_status(error: BaseException, *, bad_input: int = 2, unwritable: int = 3) -> int:
    """The exit status of a CLI stopped by ``error``, after saying why on stderr (one
    ``error:`` line, or `interrupted`'s): ``bad_input`` for a ValueError (input found bad);
    3 for an untrusted checkpoint or a diverged run (CheckpointError, DivergedError);
    ``unwritable`` for an OSError (the disk; the message names the file); a failed
    stage's own exit status for a CalledProcessError (3 if it had none); `INTERRUPTED`
    for Ctrl-C. Any other error is re-raised: it is a bug, and its traceback says where.
    Every CLI (run, ablation, screen, probe) maps its errors through this one function."""
    import subprocess
    import sys

    from experiments.study.checkpoint import CheckpointError
    from experiments.study.records import DivergedError

    if isinstance(error, KeyboardInterrupt):
        return interrupted()
    if isinstance(error, subprocess.CalledProcessError):
        command = " ".join(map(str, error.cmd[1:]))
        print(f"error: a stage failed (exit {error.returncode}): {command}", file=sys.stderr)
        return error.returncode or 3
    if isinstance(error, (CheckpointError, DivergedError)):
        code = 3
    elif isinstance(error, ValueError):
        code = bad_input
    elif isinstance(error, OSError):
        code = unwritable
    else:
        raise error
    print(f"error: {error_text(error)}", file=sys.stderr)
    return code


def run_stages(stages, *, bad_input: int = 2) -> int:
    """Run a CLI's stages, ``stages()``, and return its exit status: 0 when they finish,
    else `exit_status` of the error that stopped them (``bad_input`` for a ValueError,
    input found bad only while running). The stages compile with the persistent
    compilation cache (`experiments.study.compilation_cache`). The caller releases what
    it holds (its lock) in its own ``finally``."""
    from experiments.study import compilation_cache

    try:
        compilation_cache.enable()
        stages()
    except (Exception, KeyboardInterrupt) as e:  # noqa: BLE001 (exit_status re-raises bugs)
        return exit_status(e, bad_input=bad_input)
    return 0


def orchestrator_parser(prog: str, doc: str, written: str):
    """The argument parser of a CLI that runs other commands in order (the screen, the
    population study): ``--env``, ``--stage all / report / status``, ``--runs-dir``,
    ``--dry-run``; ``written`` names the report the report stage writes."""
    import argparse

    parser = argparse.ArgumentParser(prog=prog, description=doc.split("\n\n")[0])
    parser.add_argument("--env", choices=("acrobot", "mountaincar"), required=True)
    parser.add_argument("--stage", choices=("all", "report", "status"), default="all",
                        help=f"all: every step, resumable; report: {written} from the "
                        "probes; status: how far it is (read-only)")
    parser.add_argument("--runs-dir", default="runs",
                        help="the directory of the studies and probes (default runs; "
                        "from a pinned worktree: the main checkout's runs/)")
    parser.add_argument("--dry-run", action="store_true",
                        help="print the commands of the stages, run nothing")
    return parser


def orchestrator_main(prog: str, doc: str, written: str, argv, status, stages) -> int:
    """The whole CLI of an orchestrator (the screen): parse
    `orchestrator_parser`'s arguments; ``--stage status`` prints ``status(env, runs_dir)``;
    otherwise ``stages(args)`` runs under `run_stages` (its exit status)."""
    import sys

    parser = orchestrator_parser(prog, doc, written)
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    if args.stage == "status":
        print(status(args.env, args.runs_dir))
        return 0
    # A failed stage: its exit status (`exit_status`), after one line naming it.
    return run_stages(lambda: stages(args))


def shown(command: list[str]) -> str:
    """A command as a user would type it (``python`` for this interpreter)."""
    import sys

    return " ".join(["python", *command[1:]] if command[0] == sys.executable else command)


def run_command(command: list[str], dry_run: bool) -> None:
    """Print ``command`` as `shown`, then run it unless ``dry_run`` (an orchestrator's
    step: the screen's and the population study's; CalledProcessError if it fails)."""
    import subprocess

    print("$ " + shown(command), flush=True)
    if not dry_run:
        subprocess.run(command, check=True)
