"""Diagnosis benchmark over concealed-effect scenarios.

    python benchmarks/diagnose_scenarios.py --scenarios 30 [--json out.json] [--blind]

For each scenario (``magrs.scenarios``: the exact ring alone, several effects,
saturation, a faulty axis, outside-catalogue effects, random sets) it writes
the measured-like recording to HDF5 (the diagnosis sees only the file),
diagnoses it, and scores detection (precision, recall, F1), parameter errors,
chi2/dof before and after, the honest ``unexplained`` verdict, and held-out
localisation error before and after against the Cramer-Rao bound.

With ``--blind`` the reference poses are removed from the file first: every
configuration's pose is then fitted jointly with the effects, and the effects
that only move the magnet against the reference frame (array pose, marker
offset, magnetisation tilt, time lag) are not part of the truth.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import magrs
from magrs.diagnose import diagnose
from magrs.physics.model import CalibratedModel
from magrs.physics.scenarios import BLIND_UNIDENTIFIABLE, Scenario, make_scenario, param_errors, score
from magrs.solve.calibrated import localize_calibrated


def blind_test_localization(sc: Scenario, out: Path) -> dict:
    """Localise the scenario's test set (147 poses with truth, never seen by
    the diagnosis) with the nominal dipole and with the blind-calibrated model."""
    test = sc.data.test
    assert test.pose is not None
    before = magrs.localize(test.B, test.rig)
    model = CalibratedModel.load(out / "model.json")
    after = localize_calibrated(model, test.B, test.t, init=before.pose)
    pe0, _ = magrs.pose_errors(before.pose, test.pose)
    pe1, _ = magrs.pose_errors(after.pose, test.pose)
    # blind calibration cannot see a common shift of every sensor (it is a translation of every pose):
    # the error once the mean offset over the test set is removed shows the calibration modulo that gauge
    shift = np.mean(after.pose[:, :3] - test.pose[:, :3], axis=0)
    pe1_gauge = np.linalg.norm(after.pose[:, :3] - shift - test.pose[:, :3], axis=1)
    crb = after.position_std_mm
    return {
        "before": {"pos_mm": float(np.mean(pe0))},
        "after": {"pos_mm": float(np.mean(pe1)), "pos_mm_up_to_common_shift": float(np.mean(pe1_gauge))},
        "crb_pos_mm": float(np.mean(crb)),
    }


def run_scenario(seed: int, d: Path, blind: bool) -> dict:
    """Write scenario ``seed`` to HDF5 in ``d``, diagnose the file, and score it."""
    sc = make_scenario(seed)
    path = d / f"rec{seed}.h5"
    rec_w = sc.data.recording
    if blind:
        rec_w = dataclasses.replace(rec_w, pose=None)
    magrs.write_recording(path, rec_w)
    t0 = time.perf_counter()
    diag = diagnose(magrs.read_recording(path))
    rep = diag.to_json()
    if blind:
        diag.write(path.parent / f"diag{seed}")
    dt = time.perf_counter() - t0
    s = score(sc, rep, blind=blind)
    loc = rep.get("localization") or {}
    if blind and not (sc.truth_names & BLIND_UNIDENTIFIABLE):
        loc = blind_test_localization(sc, path.parent / f"diag{seed}")
    return {
        "seed": seed,
        "kind": sc.kind,
        "truth": sorted(sc.truth_names),
        "found": [e["name"] for e in rep["effects"]],
        **s,
        "chi2_before": rep["before"]["chi2_per_dof"],
        "chi2_after": rep["after"]["chi2_per_dof"],
        "pos_before_mm": loc.get("before", {}).get("pos_mm"),
        "pos_after_mm": loc.get("after", {}).get("pos_mm"),
        "pos_after_gauge_mm": loc.get("after", {}).get("pos_mm_up_to_common_shift"),
        "crb_mm": loc.get("crb_pos_mm"),
        "param_errors": param_errors(sc, rep),
        "seconds": dt,
    }


def print_summary(rows: list[dict], blind: bool) -> tuple[float, float, float]:
    """Print the detection, chi2, localisation and time figures; return precision, recall, F1."""
    tp, fp, fn = (sum(r[k] for r in rows) for k in ("tp", "fp", "fn"))
    prec = tp / max(tp + fp, 1)
    rec = tp / max(tp + fn, 1)
    f1 = 2 * prec * rec / max(prec + rec, 1e-12)
    ratio = [r["pos_after_mm"] / r["crb_mm"] for r in rows if r["pos_after_mm"] and r["crb_mm"]] or [float("nan")]
    inside = [r for r in rows if not r["kind"].startswith("outside")]
    print()
    print(f"scenarios: {len(rows)}; detection precision {prec:.3f}, recall {rec:.3f}, F1 {f1:.3f} (target >= 0.9)")
    print(f"unexplained verdict correct: {sum(r['unexplained_ok'] for r in rows)}/{len(rows)}")
    print(
        f"chi2/dof after (catalogue-only scenarios): median {np.median([r['chi2_after'] for r in inside]):.3f}, "
        f"max {max(r['chi2_after'] for r in inside):.3f}"
    )
    what = "test-set (blind, scenarios without frame effects)" if blind else "held-out"
    print(
        f"{what} position error: before {np.mean([r['pos_before_mm'] for r in rows if r['pos_before_mm']]):.3f} "
        f"mm, after {np.mean([r['pos_after_mm'] for r in rows if r['pos_after_mm']]):.3f} mm; "
        f"after / Cramer-Rao bound: mean {np.mean(ratio):.2f} (target <= 2)"
    )
    if blind:
        g = [r for r in rows if r["pos_after_gauge_mm"]]
        inside_ratio = np.mean([r["pos_after_gauge_mm"] / r["crb_mm"] for r in g if "outside" not in r["kind"]])
        print(
            f"  up to the common shift blind data cannot see: after {np.mean([r['pos_after_gauge_mm'] for r in g]):.3f}"
            f" mm, / Cramer-Rao bound: mean {np.mean([r['pos_after_gauge_mm'] / r['crb_mm'] for r in g]):.2f}; "
            f"catalogue-only scenarios: {inside_ratio:.2f}"
        )
    print(
        f"diagnosis time per 14,400-frame recording: mean {np.mean([r['seconds'] for r in rows]):.1f} s, "
        f"max {max(r['seconds'] for r in rows):.1f} s (target <= 120 s)"
    )
    return prec, rec, f1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--scenarios", type=int, default=30)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--json")
    ap.add_argument("--blind", action="store_true", help="remove the reference poses: blind diagnosis")
    a = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        for seed in range(a.first_seed, a.first_seed + a.scenarios):
            row = run_scenario(seed, Path(d), a.blind)
            rows.append(row)
            print(
                f"seed {seed:3d} {row['kind'][:38]:<38} "
                f"chi2/dof {row['chi2_before']:10.1f} -> {row['chi2_after']:6.2f} "
                f"fp {row['fp_names'] or '-'} fn {row['fn_names'] or '-'} unexplained ok {row['unexplained_ok']} "
                f"pos {row['pos_before_mm'] or 0:.2f}->{row['pos_after_mm'] or 0:.3f} mm "
                f"(CRB {row['crb_mm'] or 0:.3f}) "
                f"{row['seconds']:.1f} s",
                flush=True,
            )
    prec, rec, f1 = print_summary(rows, a.blind)
    if a.json:
        Path(a.json).write_text(json.dumps({"rows": rows, "precision": prec, "recall": rec, "f1": f1}, indent=2))


if __name__ == "__main__":
    main()
