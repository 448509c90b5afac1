"""α DNN: dataset, scaler, quick training of both architectures, model files, shipped model, CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

from coordinator import dnn, dnn_dataset, dnn_training  # noqa: E402
from coordinator.delay_calculator import DelayCalculator  # noqa: E402

SMALL = dnn_dataset.DatasetSpec(n_min=10, n_max=200, n_step=2, n_alpha=40, seed=4)


@pytest.fixture(scope="module")
def small():
    data = dnn_dataset.make_dataset(SMALL)
    tr, te = dnn_dataset.split(data["alpha"].size, 0.3, 0)
    return data, tr, te


def test_dataset_rows_and_consistency(small):
    data, tr, te = small
    n_fleets = len(range(10, 201, 2))
    assert data["alpha"].size == n_fleets * 40
    assert tr.size + te.size == data["alpha"].size and np.intersect1d(tr, te).size == 0
    assert abs(te.size / data["alpha"].size - 0.3) < 0.01
    assert np.all(data["alpha"] >= 0) and np.all(data["alpha"] <= 2 * np.pi / data["N"] + 1e-15)
    np.testing.assert_allclose(data["x"], data["alpha"] * data["N"] / (2 * np.pi))
    # P_norm = 0 at α = 0; at 2π/N it reaches (up to O(1/N) dips) the fleet's maximum, which
    # heterogeneity keeps just below the homogeneous bound 1 − √d
    first = data["alpha"] == 0
    np.testing.assert_allclose(data["p_norm"][first], 0, atol=1e-9)
    last = np.isclose(data["x"], 1.0)
    gap = data["p_norm"][last] - (1 - np.sqrt(data["d_mean"][last])) * 100
    assert np.all(gap < 0.05) and np.all(gap > -3.0)
    pn = data["p_norm"].reshape(-1, 40)
    assert np.all(pn.max(axis=1) - pn[:, -1] < 0.1)
    # same seed, same data
    again = dnn_dataset.make_dataset(SMALL)
    np.testing.assert_array_equal(again["p_norm"], data["p_norm"])


def test_full_size_dataset_row_count():
    spec = dnn_dataset.DatasetSpec()
    assert len(range(spec.n_min, spec.n_max + 1, spec.n_step)) * spec.n_alpha == 49_100


def test_minmax_scaler_eq13():
    X = np.array([[1.0, 5.0, 3.0], [3.0, 5.0, -1.0], [2.0, 5.0, 1.0]])
    s = dnn.MinMaxScaler.fit(X)
    Z = s.transform(X)
    np.testing.assert_allclose(Z[:, 0], [0, 1, 0.5])
    np.testing.assert_allclose(Z[:, 1], 0)      # constant column
    np.testing.assert_allclose(Z[:, 2], [1, 0, 0.5])
    np.testing.assert_allclose(s.inverse(Z), X)


@pytest.fixture(scope="module")
def trained(small):
    data, tr, te = small
    out = {}
    for arch in ("paper", "mlp"):
        m, h = dnn_training.train(data, dnn_training.TrainConfig(arch=arch, epochs=40, batch_size=64, lr=1e-2), tr, te,
                         progress=False)
        out[arch] = (m, h)
    return out


def test_training_reduces_loss_and_beats_baseline(small, trained):
    data, tr, te = small
    a = data["alpha"][te]
    baseline_mae = float(np.mean(np.abs(a - np.mean(data["alpha"][tr]))))
    for arch, (m, h) in trained.items():
        assert h["test_mse"][-1] < 0.5 * h["test_mse"][0], arch
        ev = dnn_training.evaluate(m, data, te)
        assert ev["rows"] == te.size
        assert ev["mae_rad"] < 0.5 * baseline_mae, (arch, ev, baseline_mae)
        assert ev["mse_pct"] == pytest.approx(ev["rmse_pct"] ** 2 / 100, rel=1e-9)
        assert ev["mae_deg"] == pytest.approx(math.degrees(ev["mae_rad"]))
    # the N-normalised target wins: smaller α error and far smaller P_norm error
    ep, em = (dnn_training.evaluate(trained[k][0], data, te) for k in ("paper", "mlp"))
    assert em["mae_rad"] < ep["mae_rad"]
    cm = dnn_training.p_norm_check(trained["mlp"][0], SMALL, fleets=15, targets_per_fleet=5)
    cp = dnn_training.p_norm_check(trained["paper"][0], SMALL, fleets=15, targets_per_fleet=5)
    assert cm["p_norm_mae_pp"] < 1.5 and cm["p_norm_mae_pp"] < cp["p_norm_mae_pp"]
    assert cm["exact_p_norm_max_abs_pp"] < 1e-4


def test_save_load_round_trip_and_corruption(trained, small, tmp_path):
    data, _, te = small
    m = trained["mlp"][0]
    pt, js = dnn.save_model(m, tmp_path / "m")
    m2 = dnn.load_model(tmp_path / "m")
    np.testing.assert_array_equal(m.predict_rows(data), m2.predict_rows(data))
    assert dnn.load_model(js).arch == "mlp" and dnn.load_model(pt).arch == "mlp"
    meta = json.loads(js.read_text())
    good_pt = pt.read_bytes()

    def expect(match):
        with pytest.raises(dnn.ModelFileError, match=match):
            dnn.load_model(tmp_path / "m")

    pt.write_bytes(good_pt[:-10])
    expect("SHA-256")
    pt.write_bytes(b"garbage")
    js.write_text(json.dumps({**meta, "sha256": __import__("hashlib").sha256(b"garbage").hexdigest()}))
    expect("cannot load weights")
    # weights of the other architecture, with a matching hash: shape mismatch
    pt2, _ = dnn.save_model(trained["paper"][0], tmp_path / "p")
    pt.write_bytes(pt2.read_bytes())
    js.write_text(json.dumps({**meta, "sha256": __import__("hashlib").sha256(pt2.read_bytes()).hexdigest()}))
    expect("do not fit")
    pt.write_bytes(good_pt)
    for bad, match in [({**meta, "format": "x"}, "format"), ({**meta, "arch": "cnn"}, "arch"),
                       ({**meta, "features": ["N"]}, "features"), ({**meta, "hidden": [-1]}, "hidden"),
                       ({**meta, "x_scaler": {"min": [0]}}, "x_scaler"), ({**meta, "version": 99}, "version")]:
        js.write_text(json.dumps(bad))
        expect(match)
    js.write_text("{not json")
    expect("not a valid")
    js.unlink()
    expect("not found")


def test_shipped_model_small_and_accurate():
    root = dnn.PACKAGED.parent
    size = sum(p.stat().st_size for p in root.iterdir() if p.is_file())
    assert size < 200_000
    m = dnn.load_model()
    assert m.arch == "mlp"
    # fresh fleets (seed never used in training) through the exact calculator
    spec = dnn_dataset.DatasetSpec(seed=99)
    c = dnn_training.p_norm_check(m, spec, fleets=20, targets_per_fleet=5, seed=7)
    assert c["p_norm_mae_pp"] < 0.5 and c["p_norm_max_abs_pp"] < 2.0
    assert c["dnn_s_per_query"] < c["exact_s_per_query"]
    # one concrete fleet
    rng = np.random.default_rng(3)
    P, d = rng.uniform(1.4, 1.9, 300), rng.uniform(0.45, 0.51, 300)
    calc = DelayCalculator(P, d, k=rng.permutation(300))
    a = m.predict_fleet(P, d, [5.0, 15.0, 25.0])
    assert np.all(np.abs(calc.p_norm(a) - [5.0, 15.0, 25.0]) < 1.0)


def test_cli_predict_and_bad_model(tmp_path):
    code = "import sys; from tclfleet.cli import main; sys.exit(main())"
    env = {**os.environ, "PYTHONPATH": os.getcwd(), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-c", code, "dnn", "predict", "--n", "100", "--p-norm", "10"],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 0, r.stderr
    assert "alpha =" in r.stdout
    (tmp_path / "bad.json").write_text("{}")
    r = subprocess.run([sys.executable, "-c", code, "dnn", "predict", str(tmp_path / "bad"), "--n", "100",
                        "--p-norm", "10"], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "bad.json" in r.stderr
