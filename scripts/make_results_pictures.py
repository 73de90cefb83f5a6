"""The rollout pictures of docs/results.md: for each table in the results store, the first rollout of the
lowest seed at which every row's strip is on this machine, on the table's latest profile (the strip
`rocoda eval` saved beside the run), labelled with the row's seed, success rate and subtasks; with no such
seed, each row's lowest seed whose strip is here (the labels say which).
Writes docs/images/paper_rollouts_<table>.png.
Needs the run folders the records point at (on the machine that ran them): a table with a row whose strip
is missing keeps its picture as it is (a fresh machine must not replace the committed pictures with
partial ones), unless `--partial` is given."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np
from PIL import Image

from rocoda_torch.pictures import label

ROOT = Path(__file__).resolve().parent.parent

STORE = ROOT / "benchmarks" / "results" / "paper_tables.jsonl"
IMAGES = ROOT / "docs" / "images"


def main() -> None:
    partial = "--partial" in sys.argv[1:]
    records = [json.loads(line) for line in STORE.read_text().splitlines() if line.strip()]
    records = [r for r in records if not r.get("superseded")]  # as the report: out-of-date data left out
    tables: dict[str, list[dict]] = {}
    for r in records:
        tables.setdefault(r["table"], []).append(r)
    for table, recs in tables.items():
        latest = recs[-1]["profile_digest"]  # as the report: a table's latest profile only
        recs = sorted((r for r in recs if r["profile_digest"] == latest), key=lambda r: r["seed"])
        names = {r["row"] for r in recs}
        with_strip = [r for r in recs if _strip(r).is_file()]
        if len(with_strip) < len(recs):
            print(
                f"{table}: {len(recs) - len(with_strip)} of {len(recs)} records have no strip here "
                "(low-dim runs record none; the others are in the run folders of the machine that ran them)",
                file=sys.stderr,
            )
        complete = [
            s
            for s in sorted({r["seed"] for r in recs})
            if {r["row"] for r in with_strip if r["seed"] == s} == names
        ]
        if complete:  # one seed for every row, so the rows compare like with like
            with_strip = [r for r in with_strip if r["seed"] == complete[0]]
        rows, seen = [], set()
        for r in with_strip:
            if r["row"] in seen:
                continue
            strip = _strip(r)
            seen.add(r["row"])
            ev = r["eval"]["in_distribution"]
            signals = ", ".join(f"{k} {100 * v:.0f}%" for k, v in ev["signal_rates"].items())
            text = f"{r['row']} (seed {r['seed']}): success {100 * ev['success_rate']:.0f}%; {signals}"
            rows.append(label(np.asarray(Image.open(strip).convert("RGB")), text))
        missing = sorted({r["row"] for r in recs} - seen)
        if not rows or (missing and not partial):
            if rows:
                print(f"kept docs/images/paper_rollouts_{table}.png: no strip for {missing}", file=sys.stderr)
            continue
        width = max(x.shape[1] for x in rows)
        rows = [np.pad(x, ((0, 0), (0, width - x.shape[1]), (0, 0))) for x in rows]
        out = IMAGES / f"paper_rollouts_{table}.png"
        tmp = out.with_name(f".{out.name}.partial-{os.getpid()}.png")
        Image.fromarray(np.concatenate(rows, axis=0)).save(tmp)
        os.replace(tmp, out)
        print(out)


def _strip(record: dict) -> Path:
    """The first in-distribution rollout's strip that `rocoda eval` saved beside the run."""
    return Path(record["run_dir"]) / f"eval_in_distribution_seed{1000 + record['seed']}.png"


if __name__ == "__main__":
    main()
