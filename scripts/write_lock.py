"""Write requirements.lock (or an extra's lock, ``--extra NAME``) from a ``pip install --dry-run --report``
resolution (see the locks' headers)."""
from __future__ import annotations

import json
import sys
from pathlib import Path

HEADER = """\
# Exact versions measured to work together (CPU, Python 3.11, Debian 12); scripts/setup.sh installs them.
# Refresh (README "Installation"): resolve pyproject.toml's dependencies + the test extra, constrained to a
# working venv's versions, and write the pins:
#   .venv/bin/python -m pip freeze --exclude-editable > /tmp/constraints.txt
#   .venv/bin/python -m pip install --dry-run --ignore-installed --report /tmp/report.json \\
#       -c /tmp/constraints.txt -e ".[test]" torch==2.13.0
#   .venv/bin/python scripts/write_lock.py /tmp/report.json > requirements.lock
"""

EXTRA_HEADER = """\
# What the "{extra}" extra adds to requirements.lock: exact versions measured to work with it (CPU, Python 3.11,
# Debian 12); scripts/test.sh installs them (docs/deployments.md).
# Refresh: resolve the extra constrained to a working venv's versions; the packages requirements.lock
# pins are left out:
#   .venv/bin/python -m pip freeze --exclude-editable > /tmp/constraints.txt
#   .venv/bin/python -m pip install --dry-run --ignore-installed --report /tmp/report-{extra}.json \\
#       -c /tmp/constraints.txt -e ".[{extra}]" torch==2.13.0
#   .venv/bin/python scripts/write_lock.py --extra {extra} /tmp/report-{extra}.json > requirements-{extra}.lock
"""


def _name(raw: str) -> str:
    return raw.lower().replace("_", "-").replace(".", "-")


def _base_pins() -> set[str]:
    lock = Path(__file__).resolve().parents[1] / "requirements.lock"
    names = set()
    for raw in lock.read_text().splitlines():
        line = raw.split("#", 1)[0].strip()
        if "==" in line:
            names.add(_name(line.split("==", 1)[0].split("[", 1)[0]))
    return names


def main(report_path: str, extra: str | None = None) -> int:
    with open(report_path) as f:
        report = json.load(f)
    skip = {"dnact-rl"} | (_base_pins() if extra else set())  # the project is installed editable on top, without dependencies
    pins = {}
    for item in report.get("install", []):
        meta = item["metadata"]
        if _name(meta["name"]) in skip:
            continue
        pins[meta["name"]] = meta["version"]
    if not pins:
        sys.stderr.write(f"{report_path}: no resolved packages (was it written by pip install --dry-run --report?)\n")
        return 1
    header = EXTRA_HEADER.format(extra=extra) if extra else HEADER
    sys.stdout.write(header + "".join(f"{n}=={v}\n" for n, v in sorted(pins.items(), key=lambda x: x[0].lower())))
    return 0


if __name__ == "__main__":
    args = sys.argv[1:]
    extra = None
    if len(args) == 3 and args[0] == "--extra":
        extra, args = args[1], args[2:]
    if len(args) != 1:
        sys.stderr.write("usage: python scripts/write_lock.py [--extra NAME] REPORT.json > requirements[-NAME].lock\n")
        raise SystemExit(2)
    raise SystemExit(main(args[0], extra))
