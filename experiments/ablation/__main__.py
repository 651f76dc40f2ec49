"""``python -m experiments.ablation``: the model-fidelity ablation's CLI
(`experiments.ablation.study`, whose docstring heads ``--help``)."""

import sys

from experiments.ablation.study import main

if __name__ == "__main__":
    sys.exit(main())
