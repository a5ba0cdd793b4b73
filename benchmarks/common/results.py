"""Per-run result caching, aggregation over seeds into JSON and markdown, and run metadata.

A *run* is one (group, row, seed) with a config dict holding everything its result depends on. Its result is
cached as one JSON file ``<root>/<group>/<row>/seed<seed>-<key>.json``, ``key`` a hash of
(group, row, seed, config): rerunning the benchmark with the same settings loads the file instead of
recomputing, and changing any setting gives a new key (old files are left alone).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .stats import Interval, mean_interval


def config_key(config: Any) -> str:
    """Stable 16-hex-digit hash of a JSON-serialisable config (key order does not matter)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class RunSpec:
    """One cached unit of work: a row of a group (e.g. a task) for one seed, under a config."""

    group: str
    row: str
    seed: int
    config: dict = field(hash=False)

    @property
    def key(self) -> str:
        return config_key({"group": self.group, "row": self.row, "seed": self.seed, "config": self.config})


def _safe(name: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in name)


class ResultCache:
    """One JSON file per finished run; ``get`` returns ``None`` for a run not finished yet."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, spec: RunSpec) -> Path:
        return self.root / _safe(spec.group) / _safe(spec.row) / f"seed{spec.seed}-{spec.key}.json"

    def get(self, spec: RunSpec) -> dict | None:
        path = self.path(spec)
        if not path.is_file():
            return None
        record = json.loads(path.read_text())
        return record if record.get("key") == spec.key else None

    def put(self, spec: RunSpec, result: dict, **extra: Any) -> dict:
        """Store ``result`` for ``spec`` (atomic write) and return the full record."""
        record = {
            "group": spec.group,
            "row": spec.row,
            "seed": spec.seed,
            "key": spec.key,
            "config": spec.config,
            "result": result,
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            **extra,
        }
        path = self.path(spec)
        path.parent.mkdir(parents=True, exist_ok=True)
        text = json.dumps(record, separators=(",", ":"), default=_json_default)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(text)
        os.replace(tmp, path)
        return json.loads(text)  # what a later ``get`` returns (tuples become lists, arrays lists)

    @staticmethod
    def provenance(record: dict) -> dict:
        """The keys of a stored record that ``put`` took as ``extra`` (git commit, finish time, ...)."""
        return {
            k: v for k, v in record.items() if k not in ("group", "row", "seed", "key", "config", "result")
        }

    def put_retraining(self, spec: RunSpec, record: dict, again: dict, provenance: dict[str, Any]) -> dict:
        """Store a retraining (result ``again``) of the training ``record`` that logged the same losses.

        The evaluations were made on the original training, so the record keeps its result (``train_seconds``
        included), ``finished_at`` and ``git_commit``; it takes the new ``checkpoint`` and ``retrain_seconds``, and
        the retraining is appended to ``retrainings`` with its time, ``train_seconds`` and ``provenance``.
        """
        original = self.provenance(record)
        retraining = {
            "finished_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
            "train_seconds": again["train_seconds"],
            **provenance,
        }
        result = record["result"] | {
            "checkpoint": again["checkpoint"],
            "retrain_seconds": again["train_seconds"],
        }
        retrainings = [*original.get("retrainings", []), retraining]
        return self.put(spec, result, **(original | {"retrainings": retrainings}))

    def get_or_compute(self, spec: RunSpec, compute: Callable[[], dict]) -> dict:
        """The cached record of ``spec``, computing and storing ``compute()`` first if there is none."""
        record = self.get(spec)
        return record if record is not None else self.put(spec, compute())


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def aggregate(records: Iterable[dict], metrics: Sequence[str], level: float = 0.95) -> list[dict[str, Any]]:
    """Group run records by (group, row), in first-seen order; mean and t-interval of each metric over seeds.

    Returns one entry per (group, row): ``{"group", "row", "seeds", metric: Interval.as_dict(), ...}``.
    A metric missing from some records is aggregated over the records that have it.
    """
    grouped: dict[tuple[str, str], list[dict]] = {}
    for record in records:
        grouped.setdefault((record["group"], record["row"]), []).append(record)
    out = []
    for (group, row), runs in grouped.items():
        entry: dict[str, Any] = {"group": group, "row": row, "seeds": sorted(r["seed"] for r in runs)}
        for metric in metrics:
            values = [r["result"][metric] for r in runs if metric in r["result"]]
            if values:
                entry[metric] = mean_interval(values, level).as_dict()
        out.append(entry)
    return out


def format_interval(value: dict | Interval | None, digits: int = 3) -> str:
    """``mean [low, high]``; just the mean when there is no interval (one value) or it is empty (all equal)."""
    if value is None:
        return "-"
    if isinstance(value, Interval):
        value = value.as_dict()
    mean, low, high = value["mean"], value["low"], value["high"]
    if math.isnan(low) or math.isnan(high) or low == high:
        return f"{mean:.{digits}f}"
    return f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"


def markdown_grid(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    """A markdown table: the header line, its separator, one line per row of cells."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(cells) + " |" for cells in rows]
    return "\n".join(lines) + "\n"


def markdown_table(
    entries: Sequence[dict[str, Any]],
    columns: Sequence[tuple[str, str, int]],
    labels: dict[str, str] | None = None,
    group_column: bool = True,
) -> str:
    """Markdown table of aggregated entries; ``columns`` = (metric, header, digits), ``labels`` row id -> text."""
    labels = labels or {}
    header = [*(["group"] if group_column else []), "row", "seeds", *(c[1] for c in columns)]
    rows = [
        [
            *([entry["group"]] if group_column else []),
            labels.get(entry["row"], entry["row"]),
            str(len(entry["seeds"])),
            *(format_interval(entry.get(metric), digits) for metric, _, digits in columns),
        ]
        for entry in entries
    ]
    return markdown_grid(header, rows)


def _git(*args: str, cwd: str | Path | None = None) -> str:
    try:
        proc = subprocess.run(
            ["git", *args], capture_output=True, text=True, timeout=10, check=False, cwd=cwd
        )
    except (OSError, subprocess.SubprocessError):
        return ""
    return proc.stdout.strip()


def git_commit(path: str | Path) -> str:
    """The commit of the checkout holding ``path``, with ``+dirty`` when it has local changes; else "unknown"."""
    commit = _git("rev-parse", "HEAD", cwd=path)
    if not commit:
        return "unknown"
    return commit + ("+dirty" if _git("status", "--porcelain", cwd=path) else "")


def cpu_model() -> str:
    """The CPU's model name (Linux ``/proc/cpuinfo``), else what ``platform`` knows."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def run_metadata(command: Sequence[str] | None = None) -> dict[str, Any]:
    """Git commit (and whether the tree had local changes), machine, library versions, command, time."""
    import torch

    try:
        from importlib.metadata import version

        lerobot_version = version("lerobot")
    except Exception:
        lerobot_version = "unknown"
    return {
        "git_commit": _git("rev-parse", "HEAD") or "unknown",
        "git_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
        "command": " ".join(command if command is not None else [sys.executable, *sys.argv]),
        "machine": {
            "platform": platform.platform(),
            "processor": cpu_model(),
            "cpu_count": os.cpu_count(),
            "torch_threads": torch.get_num_threads(),
            "cuda": torch.cuda.is_available(),
        },
        "python": platform.python_version(),
        "torch": torch.__version__,
        "lerobot": lerobot_version,
        "started_at": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
