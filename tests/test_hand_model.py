"""Model files: a fake MANO pickle with chumpy objects, corrupt files, the stand-in hand, keypoint conventions."""

from __future__ import annotations

import importlib.util
import os
import pickle
import sys
import types

import numpy as np
import pytest
import scipy.sparse
import torch
import trimesh

from contactart_data.conventions.keypoints import (
    KEYPOINT_NAMES,
    MEDIAPIPE_NAMES,
    MEDIAPIPE_TO_KEYPOINT,
    PARENTS,
    mediapipe_to_keypoints,
)
from contactart_data.errors import HandModelError
from contactart_data.hand import (
    HandLayer,
    hand_model_identity,
    load_hand_model,
    load_mano,
    load_mano_pkl,
    standin_hand_model,
)
from contactart_data.hand import standin as standin_module


def _fake_mano_dict(rng: np.random.Generator, ch) -> dict:
    """MANO_RIGHT.pkl's keys and shapes with random content; chumpy Ch where the official file has them."""
    v = 778
    weights = rng.random((v, 16)) ** 6
    reg = np.where(rng.random((16, v)) < 0.03, rng.random((16, v)), 0.0)
    reg /= reg.sum(1, keepdims=True)
    kintree = np.array([[4294967295, *PARENTS[1:]], list(range(16))], dtype=np.int64)
    return {
        "v_template": ch(rng.normal(size=(v, 3)) * 0.05),
        "shapedirs": ch(rng.normal(size=(v, 3, 10)) * 0.003),
        "posedirs": rng.normal(size=(v, 3, 135)) * 0.002,
        "J_regressor": scipy.sparse.csc_matrix(reg),
        "J_regressor_prior": scipy.sparse.csr_matrix(reg),  # extra keys in the official file are ignored
        "J": rng.normal(size=(16, 3)),
        "weights": weights / weights.sum(1, keepdims=True),
        "kintree_table": kintree,
        "f": rng.integers(0, v, size=(1538, 3)).astype(np.uint32),
        "hands_components": rng.normal(size=(45, 45)),
        "hands_coeffs": rng.normal(size=(1554, 45)),
        "hands_mean": rng.normal(size=45) * 0.1,
        "bs_style": "lbs",
        "bs_type": "lrotmin",
    }


def write_fake_mano(path, seed: int = 0) -> dict:
    """Pickle a fake MANO model whose arrays sit in chumpy.ch.Ch objects, with chumpy importable only meanwhile."""
    chumpy = types.ModuleType("chumpy")
    chumpy_ch = types.ModuleType("chumpy.ch")

    class Ch:
        def __init__(self, x):
            self.x = np.asarray(x)  # chumpy keeps the array in 'x', next to bookkeeping state
            self._dirty_vars = set()
            self._cache = {"r": None}

    Ch.__module__, Ch.__qualname__ = "chumpy.ch", "Ch"
    chumpy_ch.Ch = Ch
    chumpy.ch = chumpy_ch
    sys.modules["chumpy"], sys.modules["chumpy.ch"] = chumpy, chumpy_ch
    try:
        data = _fake_mano_dict(np.random.default_rng(seed), Ch)
        with open(path, "wb") as fh:
            pickle.dump(data, fh, protocol=2)
        return {k: (v.x if isinstance(v, Ch) else v) for k, v in data.items()}
    finally:
        del sys.modules["chumpy"], sys.modules["chumpy.ch"]


def test_fake_mano_pickle_loads_without_chumpy(tmp_path, monkeypatch):
    expected = write_fake_mano(tmp_path / "MANO_RIGHT.pkl")
    assert importlib.util.find_spec("chumpy") is None or "chumpy" not in sys.modules
    assert b"chumpy.ch" in (tmp_path / "MANO_RIGHT.pkl").read_bytes()
    model = load_mano(tmp_path)
    assert "chumpy" not in sys.modules
    assert model.name == "mano" and model.v_template.shape == (778, 3) and model.f.shape == (1538, 3)
    assert model.posedirs.shape == (778, 3, 135) and model.J_regressor.shape == (16, 778)
    assert np.allclose(model.v_template, expected["v_template"])
    assert np.allclose(model.J_regressor, expected["J_regressor"].toarray())
    assert model.kintree_table[0, 0] == -1 and model.tip_ids.tolist() == [745, 317, 444, 556, 673]
    out = HandLayer(model)(torch.randn(3, 48) * 0.4, torch.randn(3, 10), torch.zeros(3, 3))
    assert out.vertices.shape == (3, 778, 3) and out.keypoints.shape == (3, 21, 3)
    assert torch.isfinite(out.vertices).all()
    # The same file through the environment variable and the 'auto' choice.
    monkeypatch.setenv("CONTACTART_MANO_DIR", str(tmp_path))
    auto = load_hand_model()
    assert auto.name == "mano"
    ident = hand_model_identity(auto)
    assert ident["name"] == "mano" and ident == hand_model_identity(model) and len(ident["sha256"]) == 64


@pytest.mark.parametrize(
    "content",
    [b"", b"\x80\x02garbage that is not a pickle", b"\x80\x04\x95\x10\x00\x00\x00\x00\x00\x00\x00}\x94(X"],
    ids=["empty", "garbage", "truncated"],
)
def test_corrupt_pickle_gives_one_line_error(tmp_path, content):
    path = tmp_path / "MANO_RIGHT.pkl"
    path.write_bytes(content)
    with pytest.raises(HandModelError) as info:
        load_mano_pkl(path)
    message = str(info.value)
    assert "\n" not in message and str(path) in message and "not a readable MANO pickle" in message


def test_missing_key_bad_shape_and_foreign_class_are_named(tmp_path):
    data = write_fake_mano(tmp_path / "x.pkl")
    data.pop("posedirs")
    with open(tmp_path / "missing.pkl", "wb") as fh:
        pickle.dump(data, fh)
    with pytest.raises(HandModelError, match="missing key 'posedirs'"):
        load_mano_pkl(tmp_path / "missing.pkl")
    data["posedirs"] = np.zeros((778, 3, 134))
    with open(tmp_path / "bad.pkl", "wb") as fh:
        pickle.dump(data, fh)
    with pytest.raises(
        HandModelError, match=r"bad shape for 'posedirs': \(778, 3, 134\), expected \(778, 3, 135\)"
    ):
        load_mano_pkl(tmp_path / "bad.pkl")
    with open(tmp_path / "evil.pkl", "wb") as fh:
        pickle.dump({"v_template": os.system}, fh)  # a global function: the loader must refuse to resolve it
    with pytest.raises(HandModelError, match="unexpected class"):
        load_mano_pkl(tmp_path / "evil.pkl")
    with pytest.raises(HandModelError, match="MANO model not found"):
        load_mano(tmp_path / "nowhere")


def test_standin_is_deterministic_closed_and_sized():
    a_arrays, a_tips, _ = standin_module._build_arrays()
    b_arrays, b_tips, _ = standin_module._build_arrays()
    for key in a_arrays:
        assert np.array_equal(a_arrays[key], b_arrays[key]), key
    assert np.array_equal(a_tips, b_tips)
    model = standin_hand_model()
    mesh = trimesh.Trimesh(model.v_template, model.f, process=False)
    length = float(
        np.linalg.norm(model.v_template[model.tip_ids[2]] - model.J_regressor[0] @ model.v_template)
    )
    print(
        f"\nstand-in: {model.num_vertices} vertices, {len(model.f)} faces, watertight {mesh.is_watertight}, "
        f"winding consistent {mesh.is_winding_consistent}, euler {mesh.euler_number}, volume {mesh.volume * 1e6:.0f} cm^3, "
        f"wrist to middle tip {length:.4f} m"
    )
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.euler_number == 2 and mesh.volume > 0
    assert 0.17 <= length <= 0.20
    assert np.allclose(model.weights.sum(1), 1.0) and model.weights.min() >= 0
    assert np.allclose(model.J_regressor.sum(1), 1.0) and model.J_regressor.min() >= 0
    ident = hand_model_identity(model)
    assert ident["name"] == "standin" and ident["side"] == "right"


def test_standin_shape_space_is_sensible():
    model = standin_hand_model()
    layer = HandLayer(model, dtype=torch.float64)

    def measure(beta):
        kp = layer(
            torch.zeros(1, 48, dtype=torch.float64), torch.tensor([beta], dtype=torch.float64)
        ).keypoints[0]
        kp = kp.numpy()
        return {
            "length": np.linalg.norm(kp[12] - kp[0]),
            "finger": np.linalg.norm(kp[12] - kp[9]),
            "width": np.linalg.norm(kp[5] - kp[17]),
            "palm": np.linalg.norm(kp[9] - kp[0]),
        }

    zero = measure([0.0] * 10)
    for index, key, factor in (
        (0, "length", 1.04),
        (1, "finger", 1.06),
        (2, "width", 1.05),
        (3, "palm", 1.05),
    ):
        beta = [0.0] * 10
        beta[index] = 1.0
        ratio = measure(beta)[key] / zero[key]
        assert abs(ratio - factor) < 0.02, (index, key, ratio)


def test_keypoint_order_and_mediapipe_mapping():
    assert len(KEYPOINT_NAMES) == len(MEDIAPIPE_NAMES) == 21
    for ours, theirs in zip(
        KEYPOINT_NAMES, [MEDIAPIPE_NAMES[i] for i in np.argsort(MEDIAPIPE_TO_KEYPOINT)], strict=True
    ):
        finger = theirs.split("_")[0].lower()
        assert ours.startswith(finger), (ours, theirs)
    landmarks = np.arange(21 * 3).reshape(21, 3)
    assert np.array_equal(mediapipe_to_keypoints(landmarks), landmarks)
    # The layer's rest keypoints follow the fingers: each chain moves away from the wrist.
    kp = HandLayer(standin_hand_model())(torch.zeros(1, 48)).keypoints[0].numpy()
    for base in (1, 5, 9, 13, 17):
        d = [np.linalg.norm(kp[base + k] - kp[0]) for k in range(4)]
        assert d == sorted(d), (base, d)


def test_cli_hand_info(tmp_path):
    from click.testing import CliRunner

    from contactart_data.cli import main

    result = CliRunner().invoke(main, ["hand", "info"], env={"CONTACTART_MANO_DIR": ""})
    assert result.exit_code == 0, result.output
    assert '"name": "standin"' in result.output and '"watertight": true' in result.output
    result = CliRunner().invoke(main, ["hand", "info", "--mano-dir", str(tmp_path)])
    assert result.exit_code == 2 and "MANO model not found" in result.output
