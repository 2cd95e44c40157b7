"""What every benchmark JSON says about where it came from: the date, the command, the
machine, and the commit of the lvmarl source that was measured."""

from __future__ import annotations

import datetime
import json
import os
import platform
import subprocess
import sys
from pathlib import Path


def lvmarl_commit() -> str:
    """The commit of the imported lvmarl's checkout (``+`` when its tree has changes), or
    ``unknown`` outside a git checkout."""
    import lvmarl

    folder = Path(lvmarl.__file__).resolve().parent

    def git(*args: str) -> str:
        done = subprocess.run(
            ["git", "-C", str(folder), *args], capture_output=True, text=True, check=False
        )
        return done.stdout.strip() if done.returncode == 0 else ""

    commit = git("rev-parse", "--short", "HEAD")
    if not commit:
        return "unknown"
    return commit + ("+" if git("status", "--porcelain", "--", ".") else "")


def header(benchmark: str) -> dict:
    return {
        "benchmark": benchmark,
        "date": datetime.date.today().isoformat(),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "command": " ".join(["python", *sys.argv]),
        "lvmarl_commit": lvmarl_commit(),
    }


def publish(result: dict, out: Path | None, indent: int = 1) -> None:
    """Print ``result`` as JSON, and write it to ``out`` as well when given."""
    text = json.dumps(result, indent=indent)
    print(text)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text + "\n")
