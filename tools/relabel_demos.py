"""Relabel recorded simulator demonstrations with the expert's push past a rim (`ExpertConfig.avoid_blind_push`).

`python -m tools.relabel_demos SRC OUT [--blind-push P]` writes OUT with SRC's labels changed where the expert
that labelled them turned the bend in place (push exactly 0) while passing a non-target ostium: there the
current expert pushes on at P while it turns. Everything else (frames, annotations, shape-model caches) is
linked, not copied.

The change is exact for any folder the scripted expert labelled, driven by itself (DART) or by a policy
(DAgger): the push past the rim changes only the action the expert returns, none of the state it keeps
between steps, so on the same trajectory it would have labelled every other step the same. Where the tip was
comes from the ground-truth wire in both views (annotations.xml), triangulated; the anatomy from the
episode's seed.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from common.formats.cvat import read_cvat


class _TreeOnly:
    """What ScriptedExpert.reset reads off an environment: the vessel tree."""

    def __init__(self, tree) -> None:
        self.tree = tree


def relabel_folder(src: Path, out: Path, blind_push: float = 1.0) -> dict:
    """Writes OUT (demonstrations relabelled, the rest linked to SRC); returns counts."""
    from hardware.sim.anatomy.phantom import generate_phantom
    from hardware.sim.expert import ExpertConfig, ScriptedExpert
    from hardware.sim.fluoro.projection import triangulate_mm
    from hardware.sim.fluoro.renderer import view_geometries

    src, out = Path(src), Path(out)
    if not 0.0 < blind_push <= 1.0:
        raise ValueError(f"blind_push must be in (0, 1], got {blind_push}")
    episodes = sorted((src / "demonstrations").glob("episode_*.json"))
    if not episodes:
        raise ValueError(f"{src}: no demonstrations/episode_*.json to relabel")
    if not (src / "annotations.xml").exists():
        raise ValueError(f"{src}: no annotations.xml (the ground-truth wire): only simulator folders can be relabelled")
    if out.resolve() == src.resolve():
        raise ValueError(f"{out}: write the relabelled folder somewhere else than its source")
    tips_px = {a.name: a.points_px[0] for a in read_cvat(src / "annotations.xml") if len(a.points_px)}
    (out / "demonstrations").mkdir(parents=True, exist_ok=True)
    for entry in src.iterdir():
        if entry.name != "demonstrations" and not (out / entry.name).exists():
            os.symlink(entry.resolve(), out / entry.name)
    counts = {"episodes": 0, "steps": 0, "turning_in_place": 0, "relabelled": 0, "no_tip": 0}
    anatomy_seed, geometries, tree = None, None, None
    for path in episodes:
        payload = json.loads(path.read_text())
        if payload.get("seed") is None:
            raise ValueError(f"{path}: no anatomy seed, so the anatomy cannot be rebuilt")
        if payload["seed"] != anatomy_seed:
            anatomy_seed = payload["seed"]
            tree = generate_phantom(int(anatomy_seed))
            geometries = view_geometries(tree)
        expert = ScriptedExpert(_TreeOnly(tree), ExpertConfig(avoid_blind_push=blind_push))
        expert.reset(payload["target"], payload["wire"])
        for step in payload["steps"]:
            counts["steps"] += 1
            if step["action"][0] != 0.0:
                continue
            counts["turning_in_place"] += 1
            tips = [tips_px.get(step["frame_ids"].get(view)) for view in ("ap", "lat")]
            if any(tip is None for tip in tips):
                counts["no_tip"] += 1  # the tip out of one view: the expert's state cannot be placed
                continue
            tip_mm = triangulate_mm(geometries["ap"], tips[0], geometries["lat"], tips[1])
            where, depth, aorta_s = expert.locate(tip_mm)
            if expert.passing_ostium(where, depth, aorta_s) and not expert.engaging(where, depth, aorta_s):
                step["action"] = [float(blind_push), step["action"][1]]
                counts["relabelled"] += 1
        payload.setdefault("meta", {})["relabelled"] = {"avoid_blind_push": float(blind_push), "from": str(src)}
        tmp = out / "demonstrations" / (path.name + ".tmp")
        tmp.write_text(json.dumps(payload))
        tmp.replace(out / "demonstrations" / path.name)
        counts["episodes"] += 1
    return counts


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tools.relabel_demos", description=__doc__.splitlines()[0])
    parser.add_argument("src", type=Path, help="a demonstration folder written by model.policy.collect")
    parser.add_argument("out", type=Path, help="where the relabelled folder goes")
    parser.add_argument("--blind-push", type=float, default=1.0, help="push label while passing a rim (0-1]")
    args = parser.parse_args(argv)
    try:
        counts = relabel_folder(args.src, args.out, args.blind_push)
    except (ValueError, OSError) as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(json.dumps(counts))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
