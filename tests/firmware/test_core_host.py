"""Host builds of the C++ core: its unit tests, and the golden vectors shared with the Python law."""

from __future__ import annotations

import subprocess

import numpy as np
import pytest

from tclfleet.firmware import GOLDEN_DIR, build, gen, golden

VECTORS = ["da_hardware4", "da_case1_small", "da_regulation4"]


@pytest.mark.parametrize("real", ["float", "double"])
def test_core_unit_tests(build_dir, real):
    exe = build.build_host(f"host/test_core_{real}", build_dir)
    r = subprocess.run([str(exe)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    assert " 0 failures" in r.stdout and f"real = {real}" in r.stdout


@pytest.mark.parametrize("real", ["float", "double"])
@pytest.mark.parametrize("name", VECTORS)
def test_golden_host(build_dir, name, real):
    vec = golden.load(GOLDEN_DIR / f"{name}.json")
    exe = build.build_host(f"host/golden_{real}", build_dir)
    r = subprocess.run([str(exe)], input=golden.write_inputs(vec), capture_output=True, text=True, timeout=60,
                       check=True)
    n, m = len(vec["tcls"]), vec["config"]["samples_per_tick"]
    got, final = golden.parse_host_output(r.stdout, n, m)
    cmp = golden.compare(golden.expected_samples(vec), got)
    assert cmp.ok, cmp.as_dict()
    if real == "double":
        assert cmp.mismatches == 0
    # final state: temperatures and phases within float32 rounding of the reference
    tol = 1e-4 if real == "float" else 1e-6
    np.testing.assert_allclose(final["T"], vec["expected"]["T_end"], atol=tol)
    dth = np.angle(np.exp(1j * (np.array(final["theta"]) - vec["expected"]["theta_end"])))
    assert np.max(np.abs(dth)) < tol
    assert final["overrides"] == vec["expected"]["overrides"]
    if golden.has_duty(vec):
        # the duty channel and the lock-out: counts equal on double (±1 allowed on float), duty and
        # arc offset within rounding
        golden.check_regulation_state(vec, final, tol, exact=real == "double")
        if real == "double":
            assert final["lockouts"] == vec["expected"]["lockouts"] and min(final["lockouts"]) > 0


@pytest.mark.parametrize("variant", [{"arc_anchor": "start"},
                                     {"arc_edges": "centred", "cycle_factor": 1.25, "min_off": 0.25}])
def test_regulation_variants_host(build_dir, variant):
    """The regulation vector's inputs under other duty-channel settings (start-anchored arcs; centred
    arcs, a faster cycle, a longer OFF lock-out), the reference recomputed by the Python law: the
    host double build switches exactly like it, the float build within the tolerance."""
    vec = golden.load(GOLDEN_DIR / "da_regulation4.json")
    vec = {**vec, "config": {**vec["config"], **variant}}
    vec["expected"] = golden.reference(vec)
    n, m = len(vec["tcls"]), vec["config"]["samples_per_tick"]
    for real in ("double", "float"):
        exe = build.build_host(f"host/golden_{real}", build_dir)
        r = subprocess.run([str(exe)], input=golden.write_inputs(vec), capture_output=True, text=True, timeout=60,
                           check=True)
        got, final = golden.parse_host_output(r.stdout, n, m)
        cmp = golden.compare(golden.expected_samples(vec), got)
        assert cmp.ok, (real, cmp.as_dict())
        tol = 1e-6 if real == "double" else 1e-4
        if real == "double":
            assert cmp.mismatches == 0
        np.testing.assert_allclose(final["T"], vec["expected"]["T_end"], atol=tol)
        golden.check_regulation_state(vec, final, tol, exact=real == "double")


def test_golden_compare_detects_mismatch():
    """The tolerance check fails on a shifted edge beyond the window and on too many flips."""
    vec = golden.load(GOLDEN_DIR / "da_hardware4.json")
    ref = golden.expected_samples(vec)
    assert golden.compare(ref, ref).mismatches == 0
    bad = ref.copy()
    flat = np.nonzero(ref[1:-1, 0] == ref[:-2, 0])[0]
    quiet = [j + 1 for j in flat if (ref[max(0, j - 2):j + 4, 0] == ref[j + 1, 0]).all()]
    bad[quiet[0], 0] ^= 1                       # a flip far from any edge
    c = golden.compare(ref, bad)
    assert c.mismatches == 1 and c.outside_edge_window == 1 and not c.ok
    # a one-sample-late edge is inside the window
    edges = np.nonzero(ref[1:, 1] != ref[:-1, 1])[0] + 1
    late = ref.copy()
    late[edges[0], 1] = ref[edges[0] - 1, 1]
    c = golden.compare(ref, late)
    assert c.mismatches == 1 and c.outside_edge_window == 0 and c.ok


def test_standalone_header_is_current():
    """firmware/src/standalone_params.h is generated from the golden hardware vector."""
    assert gen.HEADER.read_text() == gen.render(), "run: python -m tclfleet.firmware.gen"
    assert gen.PYMOD.read_text() == gen.render_py(), "run: python -m tclfleet.firmware.gen"
