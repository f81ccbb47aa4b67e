"""``python -m dnact_rl.cli``: the ``dnact`` command."""
from dnact_rl.cli import main

raise SystemExit(main())
