"""python -m console.faults: run the fault suite and print its table (markdown), optionally as JSON too."""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

from console.faults.cases import FAULTS
from console.faults.run import FaultRow, run_fault


def table(rows: list[FaultRow]) -> str:
    lines = ["| fault | world | robot still after (ms) | moved after the fault (mm / deg) | operator shown | "
             "frames recorded before / read back | pass |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        still = "-" if r.still_after_ms is None else f"{r.still_after_ms:.0f}"
        moved = "-" if r.moved_mm is None else f"{r.moved_mm:.2f} / {r.moved_deg:.2f}"
        shown = (r.shown or "(nothing)").replace("|", "/")
        kept = f"{r.frames_before} / {'-' if r.frames_kept is None else r.frames_kept}"
        verdict = "yes" if r.passed else f"**no** {r.note}".strip()
        lines.append(f"| {r.fault} | {r.world} | {still} | {moved} | {shown} | {kept} | {verdict} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m console.faults", description=__doc__)
    parser.add_argument("--faults", default="", help="comma-separated parts of fault names (default: all)")
    parser.add_argument("--world", choices=("sim", "grbl", "all"), default="all")
    parser.add_argument("--json", type=Path, default=None, help="also write the rows here")
    parser.add_argument("--workdir", type=Path, default=None, help="keep each fault's recording here")
    parser.add_argument("--list", action="store_true", help="list the faults and exit")
    args = parser.parse_args(argv)
    wanted = [w.strip().lower() for w in args.faults.split(",") if w.strip()]
    faults = [f for f in FAULTS if (args.world in ("all", f.world))
              and (not wanted or any(w in f.name.lower() for w in wanted))]
    if args.list:
        for f in FAULTS:
            print(f"{f.name:28s} {f.world:5s} {f.drive:9s} {f.description}")
        return 0
    if not faults:
        parser.error(f"no fault matches --faults {args.faults!r} --world {args.world}")
    rows = []
    with tempfile.TemporaryDirectory(prefix="faults-") as tmp:
        base = args.workdir or Path(tmp)
        for i, fault in enumerate(faults):
            row = run_fault(fault, base / f"{i:02d}")
            rows.append(row)
            print(f"[{i + 1}/{len(faults)}] {row.fault} ({row.world}): {'pass' if row.passed else 'FAIL'} "
                  f"{row.note}", flush=True)
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps([dataclasses.asdict(r) for r in rows], indent=1))
    return 0 if all(r.passed for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
