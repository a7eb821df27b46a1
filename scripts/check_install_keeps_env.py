"""Check that installing the plugin into a working environment changes no installed package's version.

Reads the report of ``pip install --dry-run --report REPORT <plugin>`` (run with that environment's pip)
and the environment's ``pip list --format=json``; prints what the install would add and exits 1 if it
would replace any installed package with another version (an upgrade or a downgrade)::

    ENV=/tmp/lerobot-env  # a venv with lerobot==0.6.1 installed first
    $ENV/bin/python -m pip install --dry-run --report /tmp/report.json /path/to/lerobot-fdp
    python scripts/check_install_keeps_env.py --report /tmp/report.json --python $ENV/bin/python
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path


def canonical(name: str) -> str:
    """A distribution name as PEP 503 compares them (``Foo_Bar`` == ``foo-bar``)."""
    return re.sub(r"[-_.]+", "-", name).lower()


def installed_versions(python: str) -> dict[str, str]:
    """``{canonical name: version}`` of every package ``python``'s environment holds."""
    listing = subprocess.run(
        [python, "-m", "pip", "list", "--format=json"], capture_output=True, text=True, check=True, timeout=300
    ).stdout
    return {canonical(row["name"]): row["version"] for row in json.loads(listing)}


def planned_versions(report: dict) -> dict[str, str]:
    """``{canonical name: version}`` of every package a pip installation report would install."""
    return {canonical(item["metadata"]["name"]): item["metadata"]["version"] for item in report["install"]}


def version_changes(installed: dict[str, str], planned: dict[str, str]) -> dict[str, tuple[str, str]]:
    """``{name: (installed, planned)}`` for each installed package the plan replaces with another version."""
    return {
        name: (installed[name], version)
        for name, version in sorted(planned.items())
        if name in installed and installed[name] != version
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--report", type=Path, required=True, help="pip install --dry-run --report JSON file")
    parser.add_argument("--python", default=sys.executable, help="the environment's python (default: this one)")
    parser.add_argument(
        "--ignore", nargs="*", default=[], help="packages whose change is expected (e.g. the plugin itself)"
    )
    args = parser.parse_args(argv)

    installed = installed_versions(args.python)
    planned = planned_versions(json.loads(args.report.read_text()))
    ignore = {canonical(name) for name in args.ignore}
    changes = {name: pair for name, pair in version_changes(installed, planned).items() if name not in ignore}
    added = sorted(f"{name}=={version}" for name, version in planned.items() if name not in installed)
    kept = sorted(name for name in planned if installed.get(name) == planned[name])

    print(f"{len(installed)} packages installed; the install would add {len(added)}: {', '.join(added) or '-'}")
    if kept:
        print(f"reinstalled at the installed version: {', '.join(kept)}")
    if changes:
        for name, (old, new) in changes.items():
            print(f"CHANGED {name}: {old} -> {new}")
        print(f"{len(changes)} installed package(s) would change version", file=sys.stderr)
        return 1
    print("no installed package changes version")
    return 0


if __name__ == "__main__":
    sys.exit(main())
