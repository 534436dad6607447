#!/usr/bin/env python3
"""Reference outputs of the official WOD-E2E Rater Feedback Score, for ogd's tests.

The official metric (numpy only) lives in waymo-research/waymo-open-dataset at
src/waymo_open_dataset/metrics/python/rater_feedback_utils.py. It is not vendored here: point --official
at a checkout's copy. The script draws seeded random frames that stress every rule (rater padding and
truncation, stationary raters and the exact-zero heading carry, trust-region borders, weighted
candidates, all speeds), scores each with the official `get_rater_feedback_score`, and writes
  tests/fixtures/rfs_cases.json     input of `ogd score --cases`
  tests/fixtures/rfs_expected.json  the official rfs and is_fully_within_trust_region per case

    python3 scripts/reference/rfs_fixtures.py --official /path/to/rater_feedback_utils.py
"""
import argparse
import importlib.util
import json
import pathlib

import numpy as np


def load_official(path):
    spec = importlib.util.spec_from_file_location("rater_feedback_utils", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def rater_path(rng, v0, n_points):
    speed = max(0.0, v0 * rng.uniform(0.6, 1.3))
    curve = rng.normal(0.0, 0.03)
    h, x, y, pts = 0.0, 0.0, 0.0, []
    stop_from = rng.integers(3, 20) if rng.random() < 0.2 else None
    for t in range(n_points):
        h += curve
        v = 0.0 if (stop_from is not None and t >= stop_from) else speed
        x += 0.25 * v * np.cos(h)
        y += 0.25 * v * np.sin(h)
        pts.append([x, y])
    return np.array(pts)


def make_case(rng, k):
    kind = k % 6
    v0 = float(rng.uniform(0.0, 16.0)) if kind != 1 else 0.0
    n_raters = int(rng.integers(1, 5))  # 1..4: padding and truncation to 3
    raters = []
    for _ in range(n_raters):
        n_points = int(rng.choice([2, 12, 19, 20, 21, 25]))
        r = rater_path(rng, v0, n_points)
        if kind == 1:
            r = np.zeros((n_points, 2))  # stationary: heading (1, 0) by the zero carry
        raters.append(r)
    labels = rng.uniform(0.0, 10.0, size=n_raters).round(1)
    if kind == 2:
        labels[:] = rng.integers(0, 11, size=n_raters)
    n_cand = int(rng.integers(1, 4))
    base = raters[0]
    base20 = np.concatenate([base, np.repeat(base[-1:], max(0, 20 - len(base)), 0)])[:20]
    cands = []
    for _ in range(n_cand):
        scale = {0: 0.3, 1: 0.6, 2: 1.0, 3: 3.0, 4: 10.0, 5: 40.0}[kind]
        off = rng.normal(0.0, scale, size=(1, 2)) * np.linspace(0.1, 1.0, 20)[:, None]
        cands.append(base20 + off)
    probs = rng.dirichlet(np.ones(n_cand)) if n_cand > 1 else np.ones(1)
    return {
        "id": f"case-{k:04d}",
        "init_speed": v0,
        "inference_trajectories": np.array(cands).tolist(),
        "inference_probs": probs.tolist(),
        "rater_trajectories": [r.tolist() for r in raters],
        "rater_labels": labels.tolist(),
        "cluster": ["construction", "intersection", "pedestrian", "cut_in"][k % 4],
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--official", required=True, help="path to the official rater_feedback_utils.py")
    ap.add_argument("--out", default=str(pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures"))
    ap.add_argument("--cases", type=int, default=300)
    ap.add_argument("--seed", type=int, default=20251215)
    args = ap.parse_args()
    rfs = load_official(args.official)
    rng = np.random.default_rng(args.seed)
    cases, expected = [], []
    for k in range(args.cases):
        c = make_case(rng, k)
        out = rfs.get_rater_feedback_score(
            np.array([c["inference_trajectories"]], dtype=np.float64),
            np.array([c["inference_probs"]], dtype=np.float64),
            [[np.array(r, dtype=np.float64) for r in c["rater_trajectories"]]],
            [np.array(c["rater_labels"], dtype=np.float64)],
            np.array([c["init_speed"]], dtype=np.float64),
        )
        cases.append(c)
        expected.append({
            "id": c["id"],
            "rfs": float(out["rater_feedback_score"][0]),
            "is_fully_within_trust_region": [bool(b) for b in out["is_fully_within_trust_region"][0]],
        })
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "rfs_cases.json").write_text(json.dumps(cases))
    (out / "rfs_expected.json").write_text(json.dumps(expected, indent=1))
    inside = sum(any(e["is_fully_within_trust_region"]) for e in expected)
    print(f"wrote {len(cases)} cases ({inside} with a candidate inside a trust region) to {out}")


if __name__ == "__main__":
    main()
