"""Walls at their joints: does the joint rule change a settled silo's wall forces?

Each wall is a segment with rounded ends, and a disc over the joint of two walls meets
both. silojax drops a wall's end contact where a wall meeting it there touches the disc
along its face and the two are collinear, or the corner is convex as the disc sees it
(``forces._joint_mask``): there the end adds nothing but a second count. At a concave
corner both contacts stay. The silo's five walls meet at four corners, all concave from
inside, and its sensor bins are only bins (the force sees five segments), so the rule
should leave a silo alone. This experiment settles a closed silo at three bottom angles and
compares, on the settled bed, the normal force on each wall as the engine counts it with
the plain sum over every segment a disc overlaps, k_n δ per pair (at rest the dashpot adds
nothing).

    python experiments/wall_joints.py [--quick] [--out DIR]

Writes summary.json and summary.md under results/wall_joints/{quick,full}/ and prints where.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from silojax.core import geometry
from silojax.dem import engine
from silojax.silo import geometry as silo
from silojax.silo import presets


def measure(angle: float, n: int, bed_cache: Path, progress: bool) -> dict:
    s = presets.silo_discharge(angle, outlet=0.03, width=0.2, height=0.6, n=n, variant="fast",
                               settle_time=3.0, bed_cache=bed_cache)
    st = s.make_bed(progress=progress)
    p = s.params_closed
    delta, touch = (np.asarray(v) for v in engine.wall_contacts(s.scene, p, st))
    a, b = np.asarray(p.wall_a), np.asarray(p.wall_b)
    R = np.asarray(st.particles.radius)
    act = np.asarray(st.particles.active)
    raw = (R[:, None] - geometry.wall_distance(np.asarray(st.position), a, b) > 0) & act[:, None]
    kn = float(p.pw.kn)
    counted = kn * np.where(touch, delta, 0.0).sum(0)
    naive = kn * np.where(raw, np.maximum(R[:, None] - geometry.wall_distance(np.asarray(st.position), a, b), 0), 0).sum(0)
    weight = float(np.sum(np.asarray(st.particles.mass)[act])) * 9.81
    twice = np.flatnonzero(raw.sum(1) > touch.sum(1))
    return {"angle": angle, "n": int(act.sum()), "weight_N": weight,
            "walls": list(silo.WALL_NAMES), "normal_force_N": counted.tolist(),
            "naive_normal_force_N": naive.tolist(),
            "excess_percent": (100 * (naive - counted) / np.maximum(counted, 1e-300)).tolist(),
            "discs_at_a_joint": int(len(twice)),  # contacts the rule dropped
            "excess_of_weight_percent": float(100 * (naive.sum() - counted.sum()) / weight)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="a 150-disc silo at one angle (the tests)")
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)
    out = args.out or Path("results") / "wall_joints" / ("quick" if args.quick else "full")
    out.mkdir(parents=True, exist_ok=True)
    cases = [(30.0, 150)] if args.quick else [(5.0, 1200), (30.0, 1200), (60.0, 1200)]
    rows = [measure(a, n, out / "beds", not args.no_progress) for a, n in cases]
    (out / "summary.json").write_text(json.dumps({"quick": args.quick, "cases": rows}, indent=1))
    lines = ["# Walls at their joints: a settled silo's normal wall forces, as counted and as a plain sum", "",
             "| α | discs | contacts dropped | wall | counted, N | plain sum, N | plain sum excess |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        for w, name in enumerate(r["walls"]):
            lines.append(f"| {r['angle']:g}° | {r['n']} | {r['discs_at_a_joint']} | {name} | "
                         f"{r['normal_force_N'][w]:.4g} | {r['naive_normal_force_N'][w]:.4g} | "
                         f"{0.0 if abs(r['excess_percent'][w]) < 5e-3 else r['excess_percent'][w]:+.2f} % |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    print(f"wrote {out / 'summary.json'} and {out / 'summary.md'}")
    return 0


if __name__ == "__main__":
    import silojax

    silojax.configure()
    raise SystemExit(main())
