"""``python -m dnact_rl``: the ``dnact`` command."""
from dnact_rl.cli import main

raise SystemExit(main())
