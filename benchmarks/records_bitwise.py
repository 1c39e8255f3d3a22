"""Are two checkouts' controllers the same numbers, bit for bit? (issue #13: a speed-up must not change one)

``tests/test_golden.py`` holds two recorded trials to 1e-9.  This runs twenty trials (four
shipped scenarios at 200-1000 Hz, each with the default learned detector, the stride comb, the
SGC, the safety zone and the SGC with every optional term on) and saves, per cycle, the trigger value and decision, the guard's scale and
hard-row violation, the command, the reference, the estimates, the support force, the slack and
the wheel commands; ``--compare`` then says whether two such files are identical::

    (cd OLD && PYTHONPATH=$PWD python /path/to/benchmarks/records_bitwise.py --dump /tmp/old.npz)
    PYTHONPATH=$PWD python benchmarks/records_bitwise.py --dump /tmp/new.npz
    python benchmarks/records_bitwise.py --compare /tmp/old.npz /tmp/new.npz
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

#: scenario -> (control rate [Hz], cycles)
TRIALS = {
    "fall_S1": (200.0, 3000),
    "default": (1000.0, 9000),
    "nofall_slalom_S1": (500.0, 4000),
    "forward_fall_S2": (200.0, 2500),
}
TRIGGERS: dict[str, dict[str, Any]] = {
    "learned": {"kind": "learned"},
    "stride_comb": {"kind": "stride_comb"},
    "sgc": {"kind": "sgc"},
    "safety_zone": {"kind": "safety_zone"},
    "sgc_all_terms": {"kind": "sgc", "sgc_forward": True, "sgc_estimate_step_time": True, "sgc_trend_correction": True},
}
VECTORS = (
    "u_cmd",
    "u_ref",
    "est_position",
    "est_velocity",
    "torso_acceleration",
    "support_force_n",
    "qp_slack_n",
    "wheel_cmd_mps",
)


def dump(path: str) -> dict[str, np.ndarray]:
    """Run the trials with this checkout's code and save the per-cycle numbers to ``path``."""
    from sim.backend import InMemoryBackend
    from sim.scenario import shipped
    from walker_qp.config import load_config, merge
    from walker_qp.controller import Controller, make_solver

    out: dict[str, np.ndarray] = {}
    for name, (rate, n) in TRIALS.items():
        for label, trigger in TRIGGERS.items():
            over = {"control": {"rate_hz": rate}, "qp": {"solve_deadline_us": 1e6}, "trigger": dict(trigger)}
            cfg = merge(load_config(), over)
            ctl = Controller(cfg, make_solver(cfg))
            be = InMemoryBackend(cfg, shipped(name))
            meas = be.reset()
            rows = []
            for _ in range(n):
                cmd = ctl.step(meas)
                r = ctl.record
                vals = [
                    float(r.get("trigger_value", 0.0)),
                    float(r.get("fired", 0)),
                    float(r.get("qp_scale", 1.0)),
                    float(r.get("qp_hard_violation", 0.0)),
                ]
                for key in VECTORS:
                    vals += [float(v) for v in (r.get(key) or [0.0, 0.0])]
                rows.append(vals)
                meas = be.step(cmd)
            out[f"{name}_{label}"] = np.array(rows)
    np.savez_compressed(path, **out)  # type: ignore[arg-type]  # numpy stubs type **kwds as the allow_pickle flag
    return out


def compare(a_path: str, b_path: str) -> bool:
    """Print, per trial, whether the two files hold the same bits (and what the trial exercised)."""
    a, b = np.load(a_path), np.load(b_path)
    same = sorted(a.files) == sorted(b.files)
    for k in sorted(a.files):
        ok = k in b.files and a[k].shape == b[k].shape and np.array_equal(a[k], b[k], equal_nan=True)
        same &= ok
        print(
            f"{k:36s} {'identical' if ok else 'DIFFERENT'}  ({a[k].shape[0]} cycles, fired {int(a[k][:, 1].sum())}, "
            f"guard scaled {int((a[k][:, 2] < 1.0).sum())})"
        )
    return bool(same)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--dump", metavar="NPZ", help="run the trials with the code on PYTHONPATH and save them")
    g.add_argument("--compare", nargs=2, metavar=("A", "B"), help="compare two dumps bit for bit")
    args = p.parse_args(argv)
    if args.dump:
        dump(args.dump)
        print(f"saved {args.dump}")
        return 0
    return 0 if compare(*args.compare) else 1


if __name__ == "__main__":
    sys.exit(main())
