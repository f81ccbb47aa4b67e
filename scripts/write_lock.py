"""Write requirements.lock from a ``pip install --dry-run --report`` resolution (see the lock's header)."""
from __future__ import annotations

import json
import sys

HEADER = """\
# Exact versions measured to work together (CPU, Python 3.11, Debian 12); scripts/setup.sh installs them.
# Refresh (README "Installation"): resolve pyproject.toml's dependencies + the test extra, constrained to a
# working venv's versions, and write the pins:
#   .venv/bin/python -m pip freeze --exclude-editable > /tmp/constraints.txt
#   .venv/bin/python -m pip install --dry-run --ignore-installed --report /tmp/report.json \\
#       -c /tmp/constraints.txt -e ".[test]" torch==2.13.0
#   .venv/bin/python scripts/write_lock.py /tmp/report.json > requirements.lock
"""


def main(report_path: str) -> int:
    with open(report_path) as f:
        report = json.load(f)
    pins = {}
    for item in report.get("install", []):
        meta = item["metadata"]
        if meta["name"].lower().replace("_", "-") == "dnact-rl":
            continue  # the project itself is installed editable on top, without dependencies
        pins[meta["name"]] = meta["version"]
    if not pins:
        sys.stderr.write(f"{report_path}: no resolved packages (was it written by pip install --dry-run --report?)\n")
        return 1
    sys.stdout.write(HEADER + "".join(f"{n}=={v}\n" for n, v in sorted(pins.items(), key=lambda x: x[0].lower())))
    return 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.stderr.write("usage: python scripts/write_lock.py REPORT.json > requirements.lock\n")
        raise SystemExit(2)
    raise SystemExit(main(sys.argv[1]))
