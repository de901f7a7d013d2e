#!/usr/bin/env python3
"""Summarises `voxtau bench lod` folders (one per volume, each with its lod.json) against the
level-of-detail targets of BENCHMARKS.md: the learned method's wMAPE over the best non-learned
one at the same level (mip-map, axis tables, Gamma cells) and over the mip-map, its occluded MAE
against the mip-map's, and whether it is on the time-error Pareto front of its view and footprint.

usage: lod-summary.py [--by-volume] FOLDER... (each FOLDER/lod.json)
--by-volume: one row per volume (ranges over its views at footprints 4 and 8)."""
import json
import sys
from pathlib import Path

CLASSIC = ("mip-map", "axis tables", "Gamma cells")


def limit(volume, view):
    if view == "axis":
        return 0.9
    return 0.7 if "cloud" in volume else 0.5


def by_volume(folders):
    print("| volume | learned ÷ best non-learned, oblique | axis | learned ÷ mip-map, worst "
          "| occluded MAE ÷ mip-map's, worst | learned s / exact 4×4 s | wMAPE: learned, best "
          "non-learned, exact 4×4 (oblique, footprint 8) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | --- |")
    for folder in folders:
        rows = json.loads((Path(folder) / "lod.json").read_text())
        volume = Path(folder).name
        oblique, axis, mip, occ, times = [], [], [], [], []
        at8 = []
        for view, s in sorted({(r["view"], r["footprint"]) for r in rows}):
            if s not in (4, 8):
                continue
            at = {r["method"]: r for r in rows if r["view"] == view and r["footprint"] == s}
            learned = at["learned"]
            best = min((at[m] for m in CLASSIC), key=lambda r: r["wmape"])
            ratio = learned["wmape"] / max(best["wmape"], 1e-12)
            (axis if view == "axis" else oblique).append(ratio)
            mip.append(learned["wmape"] / max(at["mip-map"]["wmape"], 1e-12))
            occ.append(learned["occluded_mae"] / max(at["mip-map"]["occluded_mae"], 1e-12))
            times.append(learned["seconds"] / at["exact 4×4"]["seconds"])
            if s == 8 and view != "axis":
                at8.append((learned["wmape"], best["wmape"], at["exact 4×4"]["wmape"]))
        rng = lambda v: f"{min(v):.2f}–{max(v):.2f}"
        e8 = "; ".join(f"{a:.4f}, {b:.4f}, {c:.4f}" for a, b, c in at8)
        print(f"| {volume} | {rng(oblique)} | {rng(axis)} | {max(mip):.2f} | {max(occ):.2f} "
              f"| {rng(times)} | {e8} |")


def main(folders):
    print("| volume | view | footprint | learned | best non-learned | ratio | target | vs mip-map "
          "| occluded MAE learned / mip | on the Pareto front |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |")
    met = {"ratio": 0, "mip": 0, "occ": 0, "pareto": 0}
    cases = 0
    for folder in folders:
        rows = json.loads((Path(folder) / "lod.json").read_text())
        volume = Path(folder).name
        keys = sorted({(r["view"], r["footprint"]) for r in rows}, key=lambda k: (k[1], k[0]))
        for view, s in keys:
            if s < 4 or s > 8:
                continue
            at = {r["method"]: r for r in rows if r["view"] == view and r["footprint"] == s}
            learned = at["learned"]
            best = min((at[m] for m in CLASSIC), key=lambda r: r["wmape"])
            ratio = learned["wmape"] / max(best["wmape"], 1e-12)
            vs_mip = learned["wmape"] / max(at["mip-map"]["wmape"], 1e-12)
            occ = learned["occluded_mae"] / max(at["mip-map"]["occluded_mae"], 1e-12)
            dominated = any(r["seconds"] <= learned["seconds"] and r["wmape"] < learned["wmape"]
                            for m, r in at.items() if m != "learned")
            cases += 1
            met["ratio"] += ratio <= limit(volume, view)
            met["mip"] += vs_mip <= 1
            met["occ"] += occ <= 1
            met["pareto"] += not dominated
            print(f"| {volume} | {view} | {s:g} | {learned['wmape']:.4f} | {best['wmape']:.4f} "
                  f"({best['method']}) | {ratio:.2f} | ≤ {limit(volume, view)} | {vs_mip:.2f} "
                  f"| {occ:.2f} | {'yes' if not dominated else 'no'} |")
    print()
    print(f"{cases} cases: ratio target met in {met['ratio']}, not above the mip-map in "
          f"{met['mip']}, occluded MAE ≤ the mip-map's in {met['occ']}, on the Pareto front "
          f"in {met['pareto']}.")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    if sys.argv[1] == "--by-volume":
        by_volume(sys.argv[2:])
    else:
        main(sys.argv[1:])
