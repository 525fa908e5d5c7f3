"""``python compare.py --patients all``: the comparison (``ckboo compare``); see ``--help``."""

from ckboo.cli import compare_main

if __name__ == "__main__":
    raise SystemExit(compare_main())
