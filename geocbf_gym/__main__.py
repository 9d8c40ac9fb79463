"""``python -m geocbf_gym``: the command-line interface of :mod:`geocbf_gym.train.cli`."""

import sys

from geocbf_gym.train.cli import main

sys.exit(main())
