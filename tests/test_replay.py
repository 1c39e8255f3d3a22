"""Replay (issue #12): the logged commands are reproduced bit for bit from the logged measurements.

A fall trial (the tunnel fires and holds) and a fault trial (the soak's injected sensor,
backend and solver faults, deadline rejections included) are replayed; a log with one
command altered, or a cycle missing, is reported at that exact cycle with the reason.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import pytest

from sim.backend import InMemoryBackend
from sim.scenario import shipped
from sim.soak import soak
from walker_qp import replay
from walker_qp import run as run_mod
from walker_qp.config import WalkerConfig, merge
from walker_qp.controller import Controller, make_solver
from walker_qp.cyclelog import CONFIG_TOPIC, CYCLE_TOPIC, SUMMARY_TOPIC, CycleLogWriter, read_messages
from walker_qp.loop import run_loop


def test_fall_trial_replays_bit_for_bit(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    log = tmp_path / "fall.mcap"
    assert run_mod.main(["--json", "--backend", "memory", "--scenario", "sim/scenarios/fall_S1.toml",
                         "--duration", "11", "--log", str(log)]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["triggered_at_s"] is not None  # the tunnel fired: the support path is replayed too
    assert replay.main([str(log), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["identical"] and r["cycles"] == s["cycles"] == 2200 and r["log_complete"]


def test_fault_trial_replays_bit_for_bit(tmp_path: Path):
    log = tmp_path / "faults.mcap"
    out = soak(0.005, seed=4, log_path=log)  # 18 s with faults of every kind the seed draws
    kinds = [k for k, v in out["by_kind"].items() if v["injected"]]
    assert out["ok"] and len(kinds) >= 3, out
    r = replay.replay(log)
    assert r["identical"] and r["cycles"] == out["cycles"], r["first_difference"]
    cycles = list(read_messages(log, CYCLE_TOPIC))
    reasons = {c.get("qp_reason", "").split(":")[0] for c in cycles}
    assert {"solver failed", "solver exception", "deadline"} & reasons  # wall-clock and injected rejections


def _rewrite(src: Path, dst: Path, change) -> None:
    cfg = next(read_messages(src, CONFIG_TOPIC))
    with CycleLogWriter(dst, fsync=False) as w:
        w.write(CONFIG_TOPIC, 0.0, cfg)
        for c in read_messages(src, CYCLE_TOPIC):
            c = change(c)
            if c is not None:
                w.write(CYCLE_TOPIC, c["t_s"], c)
        for s in read_messages(src, SUMMARY_TOPIC):
            w.write(SUMMARY_TOPIC, 0.0, s)


def test_a_changed_command_or_a_gap_is_reported_at_its_cycle(tmp_path: Path, capsys: pytest.CaptureFixture[str]):
    log = tmp_path / "walk.mcap"
    assert run_mod.main(["--backend", "memory", "--duration", "1.5", "--no-progress", "--log", str(log)]) == 0
    capsys.readouterr()

    def nudge(c):
        if c["cycle"] == 150:
            c["u_cmd"][0] = c["u_cmd"][0] + 1e-15  # one ulp-ish: bit for bit means bit for bit
        return c

    _rewrite(log, tmp_path / "nudged.mcap", nudge)
    assert replay.main([str(tmp_path / "nudged.mcap")]) == 1
    msg = capsys.readouterr().out
    assert "first difference at cycle 150" in msg and "'u_cmd'" in msg
    _rewrite(log, tmp_path / "gap.mcap", lambda c: None if c["cycle"] == 80 else c)
    r = replay.replay(tmp_path / "gap.mcap")
    assert not r["identical"] and r["first_difference"]["cycle"] == 80 and "missing" in r["first_difference"]["why"]
    assert replay.main([str(tmp_path / "nope.mcap")]) == 2


class _InjectedEvery:
    """The primary with an injected failure every ``every``-th solve (the soak's status prefix)."""

    def __init__(self, inner: Any, every: int) -> None:
        self.inner, self.every, self.name, self.k = inner, every, inner.name, 0

    def solve(self, problem: Any) -> Any:
        sol = self.inner.solve(problem)
        self.k += 1
        return dataclasses.replace(sol, found=False, status="injected failure") if self.k % self.every == 0 else sol

    def reset(self) -> None:
        self.inner.reset()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


def test_a_second_solver_rejected_on_its_own_deadline_is_replayed(tmp_path: Path):
    """Live, with the real 500 us deadline: the primary fails (injected) and the second solver, cvxpy
    (milliseconds a solve), is rejected on what is left of the deadline, so the fallback is sent.
    Replay has no wall-clock deadline; it reproduces those cycles from the logged
    ``qp_secondary_reason`` - and without that field it would accept cvxpy's answer instead."""
    cfg = merge(WalkerConfig(), {"qp": {"secondary": "cvxpy"}})
    sc = shipped("fall_S1")
    ctl = Controller(cfg, _InjectedEvery(make_solver(cfg), 20))  # type: ignore[arg-type]
    log = tmp_path / "second.mcap"
    w = CycleLogWriter(log, fsync=False)
    w.write_config(cfg)
    try:
        run_loop(cfg, InMemoryBackend(cfg, sc), ctl, 240, w, keep_records=False)
    finally:
        w.close()
    cycles = list(read_messages(log, CYCLE_TOPIC))
    own = [c for c in cycles if c.get("qp_reason", "").startswith("solver failed: injected")
           and c.get("qp_secondary_reason", "").startswith("deadline:")
           and c["qp_secondary_reason"] != "deadline: no time left"]
    assert len(own) >= 10 and all(c["qp_source"] == "fallback" for c in own), [c.get("qp_secondary_reason")
                                                                              for c in cycles[19::20]]
    r = replay.replay(log)
    assert r["identical"] and r["cycles"] == 240, r["first_difference"]

    def forget(c: dict[str, Any]) -> dict[str, Any]:
        c.pop("qp_secondary_reason", None)
        return c

    _rewrite(log, tmp_path / "no_field.mcap", forget)
    r = replay.replay(tmp_path / "no_field.mcap")
    first = own[0]["cycle"]
    assert not r["identical"] and r["first_difference"]["cycle"] == first, r["first_difference"]
    assert r["first_difference"]["replayed_qp"][0] == "secondary"
