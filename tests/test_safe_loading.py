"""Safe loading: no file the project reads (weights, template databases) can run code.

* statically: every ``torch.load`` in ``geo6dpose/`` and ``data_scripts/`` passes
  ``weights_only=True``, no ``np.load`` passes ``allow_pickle=True``, nothing imports a pickle
  loader (pickle, dill, joblib, cloudpickle, shelve);
* dynamically: a checkpoint or ``.npy`` whose pickle calls a function (here ``os.mkdir`` of a
  marker folder) is refused with a one-line error naming the file (and ``make weights`` for
  weights), and the function never runs.
"""
from __future__ import annotations

import ast
import collections
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from geo6dpose.config import BackboneConfig
from geo6dpose.errors import DataError, WeightsError
from geo6dpose.features.backbones import BACKBONES, load_backbone

ROOT = Path(__file__).resolve().parents[1]
SOURCES = sorted(p for d in ("geo6dpose", "data_scripts") for p in (ROOT / d).rglob("*.py"))
UNSAFE_MODULES = {"pickle", "cPickle", "dill", "joblib", "cloudpickle", "shelve", "marshal"}


def _calls(tree: ast.AST, module_names: set[str], func: str):
    """Calls ``<m>.<func>(...)`` for m in ``module_names`` (e.g. torch.load, np.load)."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == func \
                and isinstance(node.func.value, ast.Name) and node.func.value.id in module_names:
            yield node


def _kw(call: ast.Call, name: str):
    kw = next((k for k in call.keywords if k.arg == name), None)
    return None if kw is None else (kw.value.value if isinstance(kw.value, ast.Constant) else "<expr>")


def unsafe_loads(source: str, name: str = "<src>") -> list[str]:
    """Every way ``source`` could unpickle: torch.load without weights_only=True, np.load with
    allow_pickle, a pickle-like module used to load (importing pickle for its exception is fine)."""
    tree = ast.parse(source, name)
    problems = []
    for call in _calls(tree, {"torch"}, "load"):
        if _kw(call, "weights_only") is not True:
            problems.append(f"{name}:{call.lineno}: torch.load without weights_only=True")
    for call in _calls(tree, {"np", "numpy"}, "load"):
        if _kw(call, "allow_pickle") not in (None, False):
            problems.append(f"{name}:{call.lineno}: np.load with allow_pickle={_kw(call, 'allow_pickle')}")
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in UNSAFE_MODULES:
            problems.append(f"{name}:{node.lineno}: from {node.module} import ...")
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] not in UNSAFE_MODULES:
                    continue
                local = alias.asname or alias.name
                if any(isinstance(c, ast.Attribute) and isinstance(c.value, ast.Name) and c.value.id == local
                       and c.attr in ("load", "loads", "Unpickler", "open") for c in ast.walk(tree)):
                    problems.append(f"{name}:{node.lineno}: {alias.name} used to load data")
    return problems


def test_sources_load_without_pickle():
    assert len(SOURCES) > 20, "source scan found too few files"
    problems = [p for path in SOURCES for p in unsafe_loads(path.read_text(), str(path.relative_to(ROOT)))]
    assert not problems, "\n".join(problems)
    n_torch = sum(1 for path in SOURCES for _ in _calls(ast.parse(path.read_text()), {"torch"}, "load"))
    assert n_torch >= 1  # the official-checkpoint loader is found, so the scan does see torch.load


@pytest.mark.parametrize("source,flagged", [
    ("import torch\nsd = torch.load(p)", True),
    ("import torch\nsd = torch.load(p, weights_only=False)", True),
    ("import torch\nsd = torch.load(p, map_location='cpu', weights_only=True)", False),
    ("import numpy as np\na = np.load(p, allow_pickle=True)", True),
    ("import numpy as np\na = np.load(p, mmap_mode='r')", False),
    ("import pickle\nx = pickle.loads(b)", True),
    ("import joblib as jl\nx = jl.load(p)", True),
    ("from dill import load", True),
    ("import pickle\ntry:\n    pass\nexcept pickle.UnpicklingError:\n    pass", False),
])
def test_the_scan_flags_unsafe_loading(source, flagged):
    assert bool(unsafe_loads(source)) == flagged


class _Payload:
    """Unpickling this calls ``os.mkdir(marker)``: harmless, and visible if it ever happens."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return os.mkdir, (self.marker,)


def _one_line(err: BaseException, *needles: str) -> None:
    msg = str(err)
    assert "\n" not in msg, repr(msg)
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"


def test_checkpoint_with_a_pickled_object_is_refused(tmp_path):
    marker = tmp_path / "code_ran"
    ckpt = tmp_path / "dinov2_vits14_pretrain.pth"
    torch.save(collections.OrderedDict(cls_token=torch.zeros(1, 1, 384), extra=_Payload(marker)), ckpt)
    with pytest.raises(WeightsError) as e:
        load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(ckpt)))
    _one_line(e.value, str(ckpt), "make weights BACKBONE=dinov2_vits14", "weights_only")
    assert "weights_only=False" not in str(e.value)  # never advise the unsafe way out
    assert not marker.exists()


def test_checkpoint_of_plain_non_tensors_is_refused(tmp_path):
    ckpt = tmp_path / "x.pth"
    torch.save({"cls_token": torch.zeros(1, 1, 384), "epoch": 3}, ckpt)
    with pytest.raises(WeightsError) as e:
        load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(ckpt)))
    _one_line(e.value, str(ckpt), "state dict of tensors", "make weights BACKBONE=dinov2_vits14")


def test_truncated_checkpoint_is_one_line(tmp_path):
    ckpt = tmp_path / "x.pth"
    torch.save({"cls_token": torch.zeros(1, 1, 384)}, ckpt)
    ckpt.write_bytes(ckpt.read_bytes()[:200])
    with pytest.raises(WeightsError) as e:
        load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(ckpt)))
    _one_line(e.value, str(ckpt), "not a readable torch checkpoint", "make weights")


def test_hf_folder_with_a_pickled_object_is_refused(tmp_path):
    import transformers

    spec = BACKBONES["dinov2_vits14"]
    folder = tmp_path / "hf"
    transformers.Dinov2Config(hidden_size=spec.embed_dim, num_hidden_layers=spec.depth, num_attention_heads=6,
                              intermediate_size=4 * spec.embed_dim, patch_size=spec.patch_size).save_pretrained(folder)
    marker = tmp_path / "code_ran"
    torch.save({"embeddings.cls_token": torch.zeros(1, 1, 384), "x": _Payload(marker)}, folder / "pytorch_model.bin")
    with pytest.raises(WeightsError) as e:
        load_backbone(BackboneConfig(name="dinov2_vits14", weights=str(folder)))
    _one_line(e.value, str(folder), "make weights BACKBONE=dinov2_vits14")
    assert not marker.exists()


def test_template_database_with_a_pickled_array_is_refused(tmp_path):
    from geo6dpose.features.pca import PCAProjection
    from geo6dpose.onboarding.database import TemplateDatabase

    db = TemplateDatabase(1, np.zeros((2, 4), np.float16), np.zeros((2, 3), np.float32), np.arange(2, dtype=np.int16),
                          np.array([0, 2]), np.eye(4)[None], np.eye(3),
                          PCAProjection(np.zeros(4, np.float32), None, np.ones(4), 4.0))
    folder = db.save(tmp_path / "obj_000001")
    TemplateDatabase.load(folder)  # intact, it loads
    marker = tmp_path / "code_ran"
    np.save(folder / "K_R.npy", np.array([_Payload(marker)], dtype=object), allow_pickle=True)
    for mmap in (True, False):
        with pytest.raises(DataError) as e:
            TemplateDatabase.load(folder, mmap=mmap)
        _one_line(e.value, "K_R.npy", "pickled", "allow_pickle=False")
    assert not marker.exists()


def test_cli_refuses_a_pickled_checkpoint_in_one_line(tmp_path, capsys, monkeypatch):
    import cv2

    from geo6dpose.cli import main

    marker = tmp_path / "code_ran"
    ckpt = tmp_path / "w.pth"
    torch.save({"cls_token": _Payload(marker)}, ckpt)
    monkeypatch.chdir(tmp_path)
    cv2.imwrite("x.png", np.zeros((8, 8, 3), np.uint8))
    rc = main(["features", "--backbone", "dinov2_vits14", "--weights", str(ckpt), "--image", "x.png",
               "--out", "f.npy"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1, err
    assert str(ckpt) in err and "make weights" in err and not marker.exists()
