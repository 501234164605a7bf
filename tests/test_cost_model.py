"""The cost model and the time budget, in-process: every limit refuses before the work it
bounds is allocated, every phase checks the budget, the chunked checks equal the unchunked
ones, and the response cap holds for the largest plan it admits."""

from __future__ import annotations

import numpy as np
import orjson
import pytest

from vsplan.planner import pipeline, timing_law
from vsplan.planner.cost_model import (
    MAX_NLP_SIZE,
    MAX_RESPONSE_BYTES,
    MAX_RESPONSE_NUMBERS,
    Budget,
    max_samples,
    min_samples,
    numbers_per_sample,
)
from vsplan.planner.errors import PlanningFailed, TooExpensive
from vsplan.planner.path_refinement import densify
from vsplan.planner.pipeline import field_settings, plan
from vsplan.planner.potential_field import FieldSettings, plan_camera_path
from vsplan.planner.reconstruction_stage import accepted_reconstruction
from vsplan.planner.request import PlanRequest

from conftest import load_scene, request_of


class ScriptedBudget(Budget):
    """A budget that runs out at its ``stop_at``-th check (deterministic: no clock), or the
    first time IPOPT's callback asks (``stop_in_solver``); records the stages checked."""

    def __init__(self, stop_at: int | None = None, stop_in_solver: bool = False) -> None:
        super().__init__()
        self.stop_at, self.stop_in_solver = stop_at, stop_in_solver
        self.stages: list[str] = []
        self.out = False

    def check(self, stage: str, **details: object) -> None:
        self.stages.append(stage)
        if self.stop_at is not None and len(self.stages) >= self.stop_at:
            self.out = True
        if self.out:
            raise PlanningFailed(
                f"planning exceeded its time budget ({stage})", reason="timeout", **details
            )

    def expired(self) -> bool:
        if self.stop_in_solver:
            self.out = True
        return self.out


def test_the_plane_check_of_a_large_plane_checks_the_budget():
    """Regression: the plane check of 256 plane marks ran for seconds unchecked."""
    from vsplan.scenes.stress import refine_request

    r = refine_request(256) | {"refine": False}
    r["initial"] = (
        np.array(r["initial"]) + np.random.default_rng(0).normal(0, 0.1, (256, 2))
    ).tolist()
    b = ScriptedBudget()
    plan(r, budget=b)
    assert "checking the plane claim" in b.stages
    k = b.stages.index("checking the plane claim")
    with pytest.raises(PlanningFailed) as info:
        plan(r, budget=ScriptedBudget(stop_at=k + 1))
    assert "plane claim" in info.value.message


def test_every_phase_checks_the_budget():
    req = request_of(load_scene("paper-like"))
    full = ScriptedBudget()
    plan(req, budget=full)
    phases = " | ".join(dict.fromkeys(full.stages))
    for phase in (
        "reconstruction",
        "potential field",
        "fitting the splines",
        "checking the splines",
    ):
        assert phase in phases, phases
    # and running out at any one of the checks stops the plan there, with that stage
    for k in sorted({1, 2, 3, len(full.stages) // 2, len(full.stages)}):
        b = ScriptedBudget(stop_at=k)
        with pytest.raises(PlanningFailed) as info:
            plan(req, budget=b)
        assert info.value.reason == "timeout" and b.stages[-1] in info.value.message


def test_the_nlp_checks_the_budget_and_ipopt_stops_inside_its_solve():
    req = request_of(load_scene("paper-like"), refine=True)
    full = ScriptedBudget()
    assert plan(req, budget=full).method == "refined"
    assert "before building the NLP" in full.stages and "after the NLP" in full.stages
    b = ScriptedBudget(stop_in_solver=True)  # runs out at IPOPT's first iteration
    with pytest.raises(PlanningFailed) as info:
        plan(req, budget=b)
    assert info.value.reason == "timeout" and "after the NLP" in info.value.message


def test_a_cancelled_budget_stops_with_its_own_reason():
    import threading

    cancel = threading.Event()
    cancel.set()
    with pytest.raises(PlanningFailed) as info:
        plan(request_of(load_scene("mixed-1-007")), budget=Budget(None, cancel))
    assert info.value.reason == "cancelled"


def test_a_path_beyond_the_response_cap_is_refused_before_the_field(monkeypatch):
    def must_not_run(*a, **k):
        raise AssertionError("the potential field ran")

    monkeypatch.setattr(pipeline, "plan_camera_path", must_not_run)
    with pytest.raises(TooExpensive) as info:
        plan(request_of(load_scene("paper-like"), step=1e-4))
    e = info.value
    assert e.code == "too_expensive" and e.details["limit"] == "samples"
    assert e.details["maximum"] == max_samples(11) < e.details["value"]


def test_the_field_stops_at_the_sample_cap_as_it_grows():
    req = PlanRequest.from_dict(request_of(load_scene("paper-like")))
    rec = accepted_reconstruction(req)
    from vsplan.planner.parameterization import upsilon_from_pose

    ups0 = upsilon_from_pose(rec.rotation, rec.translation)
    settings = field_settings(req)
    full = plan_camera_path(req.camera, rec.points, ups0, settings)
    N = len(full.path)

    def capped(cap: int) -> FieldSettings:
        return FieldSettings(**{**settings.__dict__, "max_samples": cap})

    # a cap of exactly N admits the path, with the same samples
    same = plan_camera_path(req.camera, rec.points, ups0, capped(N))
    np.testing.assert_array_equal(same.path, full.path)
    for cap in (N - 1, N // 2):
        with pytest.raises(TooExpensive) as info:
            plan_camera_path(req.camera, rec.points, ups0, capped(cap))
        assert info.value.details == {"limit": "samples", "value": cap + 1, "maximum": cap}


def test_min_samples_is_a_lower_bound_of_the_fields_path():
    for name in ("paper-like", "mixed-1-007", "hard-2-000", "occlusion-3-013"):
        p = plan(request_of(load_scene(name)))
        length = float(np.linalg.norm(p.camera_path[0]))
        assert min_samples(length, 0.01) <= len(p.times)


def test_a_refine_above_the_nlp_limit_is_refused_before_any_work(monkeypatch):
    def must_not_run(*a, **k):
        raise AssertionError("the reconstruction ran")

    monkeypatch.setattr(pipeline, "accepted_reconstruction", must_not_run)
    scene = load_scene("paper-like")
    occ = scene["occlusions"] * (MAX_NLP_SIZE // 8)
    with pytest.raises(TooExpensive) as info:
        plan(request_of(scene, occlusions=occ, refine=True))
    assert info.value.details["limit"] == "nlp_size"


def test_a_rescue_above_the_nlp_limit_is_not_tried_and_says_so():
    scene = load_scene("paper-like")
    occ = scene["occlusions"] * (MAX_NLP_SIZE // 8)
    with pytest.raises(PlanningFailed) as info:
        plan(request_of(scene, occlusions=occ, max_iterations=3))
    assert info.value.reason == "max_iterations"
    assert "rescue NLP was not tried" in info.value.message


def test_densify_refuses_before_allocating_beyond_its_cap():
    knots = np.linspace([1.0, 0, 0, 0, 0, 0], np.zeros(6), 10)
    count = len(densify(knots, 0.01))
    assert count >= 101  # 1.0 long at steps of at most 0.01
    assert len(densify(knots, 0.01, max_samples=count)) == count
    with pytest.raises(TooExpensive) as info:
        densify(knots, 0.01, max_samples=count - 1)
    assert info.value.details == {"limit": "samples", "value": count, "maximum": count - 1}


def test_the_chunked_spline_check_equals_the_unchunked_one(monkeypatch):
    """The spline check in chunks of one interval (the oracle: one chunk of everything)."""
    for name in ("occlusion-3-013", "paper-like", "mixed-1-004"):
        req = request_of(load_scene(name))
        whole = plan(req)
        monkeypatch.setattr(timing_law, "CHECK_CHUNK", 1)
        chunked = plan(req)
        monkeypatch.undo()
        np.testing.assert_array_equal(whole.features, chunked.features)
        assert whole.diagnostics.min_border_px == chunked.diagnostics.min_border_px
        assert whole.diagnostics.min_occlusion_px == chunked.diagnostics.min_occlusion_px
        assert whole.diagnostics.inserted_samples == chunked.diagnostics.inserted_samples


def _numbers(value) -> int:
    if isinstance(value, list):
        return sum(_numbers(v) for v in value)
    return 1


def test_numbers_per_sample_counts_the_responses_arrays():
    """The cost model's count against a real response (independent: counts the lists)."""
    for name in ("paper-like", "mixed-1-007"):
        d = plan(request_of(load_scene(name))).to_dict()
        N, n = len(d["times"]), len(d["features"][0])
        counted = sum(_numbers(d[k]) for k in ("times", "features", "rho", "camera_path"))
        counted += sum(_numbers(v) for v in d["spline"].values())
        # the coefficients have N-1 rows, the model counts N (an upper bound by 12 n)
        assert counted == N * numbers_per_sample(n) - 12 * n


@pytest.mark.parametrize("n", [1, 4, 11, 64, 256])
def test_the_largest_admitted_response_is_under_32_mib(n):
    """A response of max_samples(n) samples with every number at its longest JSON form."""
    N = max_samples(n)
    assert N * numbers_per_sample(n) <= MAX_RESPONSE_NUMBERS
    worst = -1.2345678901234567e-300  # 24 characters
    doc = {
        "times": [worst] * N,
        "features": np.full((N, n, 2), worst).tolist(),
        "rho": np.full((N, n), worst).tolist(),
        "camera_path": np.full((N, 6), worst).tolist(),
        "spline": {
            "breaks": [worst] * N,
            "features_coefficients": np.full((4, N - 1, 2 * n), worst).tolist(),
            "rho_coefficients": np.full((4, N - 1, n), worst).tolist(),
        },
        "diagnostics": {
            "refinement": None,
            "min_occlusion_px": [worst] * 64,
            "influence_px": [worst] * 64,
        },
        "warnings": ["w" * 300] * 100,
    }
    assert len(orjson.dumps(doc)) < MAX_RESPONSE_BYTES


def test_a_real_plan_near_the_sample_cap_is_under_32_mib_in_every_encoding():
    import base64

    import msgpack

    from vsplan.scenes.stress import circle_request

    p = plan(circle_request(step=5.5e-4, occlusions=0))
    assert 0.9 * max_samples(256) < len(p.times) <= max_samples(256)
    doc = p.to_dict(arrays=True)
    lists = orjson.dumps(doc, option=orjson.OPT_SERIALIZE_NUMPY)
    assert 16 * 1024 * 1024 < len(lists) < MAX_RESPONSE_BYTES

    def encode(value, data):
        if isinstance(value, np.ndarray):
            return {"dtype": "<f8", "shape": list(value.shape), "data": data(value)}
        if isinstance(value, dict):
            return {k: encode(v, data) for k, v in value.items()}
        if isinstance(value, list):
            return [encode(v, data) for v in value]
        return value

    b64 = orjson.dumps(encode(doc, lambda a: base64.b64encode(a.tobytes()).decode()))
    raw = msgpack.packb(encode(doc, lambda a: a.tobytes()))
    assert len(raw) < len(b64) < len(lists)
