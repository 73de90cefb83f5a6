"""Shared by the benchmark scripts: machine description, a markdown table, the RESULT lines."""

from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path

DOCS = Path(__file__).resolve().parent.parent / "docs" / "benchmarks"


def pin_to_one_core() -> str:
    """Run on a single core so per-core figures mean what they say."""
    if hasattr(os, "sched_setaffinity"):
        core = min(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {core})
        return f"pinned to core {core}"
    return "not pinned (no sched_setaffinity)"


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        info = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        info = []
    fields = dict(line.split(":", 1) for line in info if ":" in line)
    fields = {k.strip(): v.strip() for k, v in fields.items()}  # the last core's, as every core is alike here
    cpu = fields.get("model name", cpu)
    # Hosts named alike ("AMD EPYC") differ: the same training row ran 2.5 times slower on one of them
    # than on another here, so the record names the widest vector unit and the clock, which torch's
    # kernels depend on.
    flags = set(fields.get("flags", "").split())
    vector = next((f for f in ("avx512f", "avx2", "avx") if f in flags), None)
    if vector or "cpu MHz" in fields:
        extra = [vector.replace("avx512f", "avx512") if vector else "no avx"]
        if "cpu MHz" in fields:
            extra.append(f"{float(fields['cpu MHz']) / 1000:.1f} GHz")
        cpu = f"{cpu} ({', '.join(extra)})"
    import mujoco

    gl = os.environ.get("MUJOCO_GL", "default")
    return (
        f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, mujoco {mujoco.__version__}, "
        f"MUJOCO_GL={gl}, {datetime.date.today().isoformat()}"
    )


def table(header: list[str], rows: list[list[object]]) -> str:
    cells = [header] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    fmt = lambda r: "| " + " | ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) + " |"
    sep = "|" + "|".join("-" * (w + 2) for w in widths) + "|"
    return "\n".join([fmt(cells[0]), sep] + [fmt(r) for r in cells[1:]])


def report(
    script: str, title: str, body: str, results: dict[str, float], quick: bool, page: str | None = None
) -> None:
    """Print the table, write it to docs/benchmarks/<page or script>.md (a quick run to <...>.quick.md,
    which git ignores: checking a change must not replace the full measurement the docs cite), end with
    RESULT lines."""
    mode = "quick run (--quick)" if quick else "full run"
    rerun = f"Regenerate with `python benchmarks/{script}.py{' --quick' if quick else ''}`."
    text = f"# {title}\n\nMeasured on: {machine()}; {mode}.\n{rerun}\n\n{body}\n"
    print(text)
    DOCS.mkdir(parents=True, exist_ok=True)
    out = DOCS / f"{page or script}{'.quick' if quick else ''}.md"
    tmp = DOCS / f".{out.name}.partial"
    tmp.write_text(text)
    os.replace(tmp, out)
    for name, value in results.items():
        print(f"RESULT {name}={value:.4g}")
