"""The demo's cases and the comparison report's table of what differs between them."""
from __future__ import annotations

import dataclasses

from controller.commands.demo import DEMO_CASES, scenario_path
from controller.compensation.osi_params import OsiParams
from controller.config.testdef import load_test
from controller.reports.case_settings import ABSENT, differing_settings
from rths_common.tomlconfig import load_toml


def _case_configs() -> list[dict]:
    return [load_toml(scenario_path(c.scenario)) for c in DEMO_CASES]


def test_the_demo_cases_differ_only_in_the_compensator():
    # same structure, record, integrator, noise, control loop and safety: the J values compare the
    # compensators alone
    # (the resolved definitions: a table one file spells out may be the defaults in another)
    rest = []
    for case in DEMO_CASES:
        cfg = load_test(scenario_path(case.scenario))
        rest.append(dataclasses.replace(cfg, compensation=None, test=dataclasses.replace(cfg.test, name="")))
    assert rest[0] == rest[1] == rest[2]


def test_osi_as_published_is_the_seeds_method_with_three_named_safeguards():
    published, ours = (cfg["compensation"]["params"] for cfg in _case_configs()[1:])
    d = OsiParams()
    # seed Eq. 3 with the 14.5 ms lag the sweep identifies, target paired at K, n_u 6, lambda 0.98,
    # plain RLS, no filter on the regressor
    assert published["k_lag"] == published["id_delay"] == 15
    assert published.get("n_u", d.n_u) == 6 and published.get("forgetting_factor", d.forgetting_factor) == 0.98
    assert published["normalize"] is False
    assert published.get("velocity_notch_hz", d.velocity_notch_hz) == 0.0
    assert published.get("velocity_filter_hz", d.velocity_filter_hz) == 0.0
    # gates and bounds off; the three kept safeguards at our values (the health monitor acts only
    # when the machine stalls: docs/osi.md)
    assert published["gate_vel_m_per_s"] == published["gate_disp_m"] == 0.0
    assert published["du_max_m"] >= 10.0 and published["du_vel_factor"] >= 1e6
    assert published["p0_ar_ratio"] == d.p0_ar_ratio and published["trace_max"] == d.trace_max
    assert published["health_ratio"] == d.health_ratio and published["theta_max"] == d.theta_max
    # ours: the identification delay (K shorter than D)
    assert ours["k_lag"] < ours["id_delay"]


def test_differing_settings_lists_only_what_differs_with_its_doc():
    rows = differing_settings(_case_configs())
    by_key = {r[0]: r for r in rows}
    assert by_key["compensator"][1:4] == ["none", "osi", "osi"]
    assert by_key["control loop"][1] == by_key["control loop"][2] == by_key["control loop"][3] \
        == "pid + delta-P compensation"
    assert by_key["osi.k_lag"][1:4] == [ABSENT, 15, 2]
    assert by_key["osi.normalize"][1:4] == [ABSENT, False, True]
    assert by_key["osi.velocity_notch_hz (Hz)"][1:4] == [ABSENT, 0.0, 96.0]
    assert by_key["osi.p0"][1:4] == [ABSENT, 1.0e4, 100.0]
    # the same in both OSI cases: not listed (id_delay 15, n_u 6, trace_max 20 ...)
    assert "osi.id_delay" not in by_key and "osi.n_u" not in by_key and "osi.trace_max" not in by_key
    # what it does = the parameter's own documentation
    doc = OsiParams.__dataclass_fields__["normalize"].metadata
    assert by_key["osi.normalize"][-1] == next(iter(doc.values()))["doc"]


def test_lambda_alias_and_defaults_resolve_to_the_same_value():
    a = {"compensation": {"name": "osi", "params": {"lambda": 0.98}}}
    b = {"compensation": {"name": "osi", "params": {}}}
    c = {"compensation": {"name": "osi", "params": {"forgetting_factor": 0.96}}}
    keys = [r[0] for r in differing_settings([a, b])]
    assert keys == ["compensator", "control loop"]
    assert [r[1:3] for r in differing_settings([a, c]) if r[0] == "osi.forgetting_factor"] == [[0.98, 0.96]]
