"""Malformed inputs give one-line errors naming the file and the field; outputs are atomic.

A tiny but complete BOP dataset is written into ``tmp_path`` (one box model, one 64x48 RGB-D
image, its GT, a result CSV of the GT pose) and evaluated once as it is, so every failure below
is caused by the one thing each case breaks: truncated PNGs, JSON with missing keys or wrong
types, CSVs with wrong columns, a models_info without a (valid) diameter, detections of objects
the dataset does not have, a template database without its object id. Each must raise a
:class:`Geo6DError` whose message is one line naming the file and the field, and the CLI must
print that line and exit 2, without a traceback.

Interrupted writes (an exception or KeyboardInterrupt in the middle) must leave either no file
or the previous complete one, and no temporary file: result CSV, JSON, detections, template
database.
"""
from __future__ import annotations

import contextlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh

from geo6dpose import io as gio
from geo6dpose.bop import results as bop_results
from geo6dpose.bop.dataset import BopDataset
from geo6dpose.bop.detections import Detection, load_cnos_detections, mask_to_rle, save_cnos_detections
from geo6dpose.bop.protocols import build_priors
from geo6dpose.bop.results import PoseEstimate, read_results_csv, write_results_csv
from geo6dpose.cli import main
from geo6dpose.errors import DataError
from geo6dpose.features.pca import PCAProjection
from geo6dpose.onboarding import database as dbmod
from geo6dpose.onboarding.database import TemplateDatabase

W, H = 64, 48
R_GT = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]
T_GT = [1.0, 2.0, 300.0]


def one_line(err: BaseException, file: str, *fields: str) -> str:
    """The error is a DataError naming ``file`` with a one-line message holding every field.

    Fields are looked up in the message without the path: pytest's tmp_path contains the test's
    name, which would match words like "truncated" by itself.
    """
    msg = str(err)
    assert isinstance(err, DataError), f"{type(err).__name__}: {msg}"
    assert "\n" not in msg and msg.strip(), repr(msg)
    assert err.path is not None and file in str(err.path), f"{file!r} not the file of {msg!r}"
    for n in fields:
        assert n in err.detail, f"{n!r} not in {err.detail!r}"
    return msg


def without_tmp(line: str, tmp: Path) -> str:
    """A CLI line with the tmp folder (named after the test) replaced by ``<tmp>``."""
    return line.replace(str(tmp), "<tmp>")


def _json(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


@pytest.fixture
def tiny(tmp_path) -> dict[str, Path]:
    """A complete BOP dataset ``tiny`` (object 1, scene 1, image 0) and a GT result CSV."""
    ds = tmp_path / "bop" / "tiny"
    (ds / "models").mkdir(parents=True)
    trimesh.creation.box(extents=(30, 40, 50)).export(ds / "models" / "obj_000001.ply")
    _json(ds / "models" / "models_info.json", {"1": {
        "diameter": float(np.sqrt(30**2 + 40**2 + 50**2)), "min_x": -15, "min_y": -20, "min_z": -25,
        "size_x": 30, "size_y": 40, "size_z": 50,
        "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]}})
    scene = ds / "test" / "000001"
    rng = np.random.default_rng(0)
    for folder, im in (("rgb", rng.integers(0, 256, (H, W, 3), dtype=np.uint8)),
                       ("depth", rng.integers(200, 400, (H, W), dtype=np.uint16))):
        (scene / folder).mkdir(parents=True)
        cv2.imwrite(str(scene / folder / "000000.png"), im)
    (scene / "mask_visib").mkdir()
    mask = np.zeros((H, W), np.uint8)
    mask[10:30, 20:40] = 255
    cv2.imwrite(str(scene / "mask_visib" / "000000_000000.png"), mask)
    _json(scene / "scene_camera.json", {"0": {"cam_K": [500.0, 0, 32, 0, 500.0, 24, 0, 0, 1], "depth_scale": 1.0}})
    _json(scene / "scene_gt.json", {"0": [{"obj_id": 1, "cam_R_m2c": R_GT, "cam_t_m2c": T_GT}]})
    _json(scene / "scene_gt_info.json", {"0": [{"visib_fract": 0.9, "bbox_visib": [20, 10, 20, 20]}]})
    _json(ds / "test_targets_bop19.json", [{"scene_id": 1, "im_id": 0, "obj_id": 1, "inst_count": 1}])
    csv = tmp_path / "gt_tiny-test.csv"
    write_results_csv(csv, [PoseEstimate(1, 0, 1, 1.0, np.reshape(R_GT, (3, 3)), np.array(T_GT), 0.1)])
    det = tmp_path / "det.json"
    _json(det, [{"scene_id": 1, "image_id": 0, "category_id": 1, "bbox": [20, 10, 20, 20], "score": 0.9,
                 "time": 0.1, "segmentation": mask_to_rle(mask > 0)}])
    return {"root": tmp_path / "bop", "ds": ds, "scene": scene, "csv": csv, "det": det, "out": tmp_path / "scores"}


def evaluate_cli(tiny, capsys) -> tuple[int, str]:
    rc = main(["evaluate", "--dataset-root", str(tiny["root"]), "--dataset", "tiny", "--result", str(tiny["csv"]),
               "--metrics", "mssd,mspd", "--out", str(tiny["out"])])
    return rc, capsys.readouterr().err


def test_the_intact_tiny_dataset_evaluates_to_one(tiny, capsys):
    rc, err = evaluate_cli(tiny, capsys)
    assert rc == 0, err
    scores = json.loads((tiny["out"] / "scores_bop19.json").read_text())
    assert scores["bop19_average_recall_mssd"] == 1.0 and scores["bop19_average_recall_mspd"] == 1.0
    priors = build_priors(BopDataset(tiny["root"], "tiny"), "cnos-tgt", detections_path=tiny["det"])
    assert [p.obj_id for p in priors[(1, 0)]] == [1]


# ---- JSON and CSV files, through the CLI ---------------------------------------------------------


def _edit_json(rel: str, edit):
    def apply(t):
        path = t["ds"] / rel if not rel.startswith("test/") else t["scene"] / rel.split("/", 2)[2]
        obj = json.loads(path.read_text())
        edit(obj)
        path.write_text(json.dumps(obj))
    return apply


def _csv_lines(edit):
    def apply(t):
        lines = t["csv"].read_text().splitlines()
        t["csv"].write_text("\n".join(edit(lines)) + "\n")
    return apply


def _swap_row(fields):
    return _csv_lines(lambda ls: [ls[0], ",".join(fields(ls[1].split(",")))])


CASES = {
    "models_info without diameter": (_edit_json("models/models_info.json", lambda o: o["1"].pop("diameter")),
                                     ["models_info.json", "'diameter'", "object 1"]),
    "models_info zero diameter": (_edit_json("models/models_info.json", lambda o: o["1"].update(diameter=0)),
                                  ["models_info.json", "'diameter'", "positive"]),
    "models_info diameter a string": (_edit_json("models/models_info.json", lambda o: o["1"].update(diameter="big")),
                                      ["models_info.json", "diameter", "finite number"]),
    "models_info entry a list": (_edit_json("models/models_info.json", lambda o: o.update({"1": [1, 2]})),
                                 ["models_info.json", "object 1"]),
    "symmetries not a list": (_edit_json("models/models_info.json", lambda o: o["1"].update(symmetries_discrete=5)),
                              ["models_info.json", "'symmetries_discrete'", "list"]),
    "symmetry of 15 numbers": (_edit_json("models/models_info.json",
                                          lambda o: o["1"]["symmetries_discrete"][0].pop()),
                               ["models_info.json", "symmetries_discrete[0]", "16"]),
    "continuous symmetry without axis": (_edit_json("models/models_info.json", lambda o: o["1"].update(
        symmetries_continuous=[{"offset": [0, 0, 0]}])), ["models_info.json", "'axis'", "symmetries_continuous[0]"]),
    "scene_gt without cam_t_m2c": (_edit_json("test/x/scene_gt.json", lambda o: o["0"][0].pop("cam_t_m2c")),
                                   ["scene_gt.json", "'cam_t_m2c'", "image 0 instance 0"]),
    "scene_gt obj_id a string": (_edit_json("test/x/scene_gt.json", lambda o: o["0"][0].update(obj_id="1")),
                                 ["scene_gt.json", "obj_id", "integer"]),
    "scene_gt image not a list": (_edit_json("test/x/scene_gt.json", lambda o: o.update({"0": 7})),
                                  ["scene_gt.json", "image 0", "list"]),
    "scene_gt rotation of 8 numbers": (_edit_json("test/x/scene_gt.json", lambda o: o["0"][0]["cam_R_m2c"].pop()),
                                       ["scene_gt.json", "cam_R_m2c", "9"]),
    "scene_gt truncated": (lambda t: (t["scene"] / "scene_gt.json").write_text('{"0": [{"obj_id": 1, "cam_R'),
                           ["scene_gt.json", "malformed JSON"]),
    "scene_gt_info visib_fract a word": (_edit_json("test/x/scene_gt_info.json",
                                                    lambda o: o["0"][0].update(visib_fract="most")),
                                         ["scene_gt_info.json", "visib_fract"]),
    "scene_gt_info bbox of 2 numbers": (_edit_json("test/x/scene_gt_info.json",
                                                   lambda o: o["0"][0].update(bbox_visib=[1, 2])),
                                        ["scene_gt_info.json", "bbox_visib", "4"]),
    "scene_gt_info entry a number": (_edit_json("test/x/scene_gt_info.json", lambda o: o.update({"0": [3]})),
                                     ["scene_gt_info.json", "image 0"]),
    "scene_camera cam_K a string": (_edit_json("test/x/scene_camera.json", lambda o: o["0"].update(cam_K="K")),
                                    ["scene_camera.json", "cam_K"]),
    "scene_camera without cam_K": (_edit_json("test/x/scene_camera.json", lambda o: o["0"].pop("cam_K")),
                                   ["scene_camera.json", "'cam_K'"]),
    "targets without inst_count": (_edit_json("test_targets_bop19.json", lambda o: o[0].pop("inst_count")),
                                   ["test_targets_bop19.json", "'inst_count'", "target 0"]),
    "targets obj_id a float": (_edit_json("test_targets_bop19.json", lambda o: o[0].update(obj_id=1.5)),
                               ["test_targets_bop19.json", "target 0", "integers"]),
    "csv header of 6 columns": (_csv_lines(lambda ls: ["scene_id,im_id,obj_id,score,R,t"] + ls[1:]),
                                ["gt_tiny-test.csv", "line 1", "header"]),
    "csv header R and t swapped": (_csv_lines(lambda ls: ["scene_id,im_id,obj_id,score,t,R,time"] + ls[1:]),
                                   ["gt_tiny-test.csv", "line 1", "header"]),
    "csv row of 8 columns": (_swap_row(lambda f: f + ["0"]), ["gt_tiny-test.csv", "line 2", "8", "expected 7"]),
    "csv R of 8 numbers": (_swap_row(lambda f: f[:4] + [" ".join(f[4].split()[:8])] + f[5:]),
                           ["gt_tiny-test.csv", "line 2", "'R'"]),
    "csv obj_id not an integer": (_swap_row(lambda f: f[:2] + ["one"] + f[3:]),
                                  ["gt_tiny-test.csv", "line 2", "'obj_id'"]),
    "csv t not finite": (_swap_row(lambda f: f[:5] + ["1 2 nan"] + f[6:]), ["gt_tiny-test.csv", "line 2", "'t'"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_malformed_file_is_a_one_line_cli_error(tiny, capsys, case):
    break_it, needles = CASES[case]
    break_it(tiny)
    rc, err = evaluate_cli(tiny, capsys)
    assert rc == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    line = without_tmp(lines[0], tiny["root"].parent)
    assert line.startswith("geo6dpose evaluate: error: <tmp>/"), line
    for n in needles:
        assert n in line, f"{n!r} not in {line!r}"
    assert not (tiny["out"] / "scores_bop19.json").exists()  # nothing written from bad input


def test_cli_subprocess_prints_one_line_and_exits_2(tiny):
    """The same contract end to end in a fresh interpreter (no in-process exception handling)."""
    CASES["models_info without diameter"][0](tiny)
    png = tiny["scene"] / "rgb" / "000000.png"
    png.write_bytes(png.read_bytes()[:-20])
    for args, needles in (
        (["evaluate", "--dataset-root", tiny["root"], "--dataset", "tiny", "--result", tiny["csv"],
          "--metrics", "mssd", "--out", tiny["out"]], ["models_info.json", "'diameter'"]),
        (["features", "--backbone", "classical", "--layer", "1", "--image", png, "--out", tiny["out"] / "f.npy"],
         ["000000.png", "truncated PNG"]),
    ):
        p = subprocess.run([sys.executable, "-m", "geo6dpose", *map(str, args)], capture_output=True, text=True,
                           timeout=300)
        assert p.returncode == 2, p.stderr
        assert len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr, p.stderr
        line = without_tmp(p.stderr.strip(), tiny["root"].parent)
        assert all(n in line for n in needles), line


# ---- models --------------------------------------------------------------------------------------

def _ascii_ply(path: Path, vertices, faces, extra_header: str = "") -> None:
    lines = ["ply", "format ascii 1.0", extra_header.strip(), f"element vertex {len(vertices)}",
             "property float x", "property float y", "property float z", f"element face {len(faces)}",
             "property list uchar int vertex_indices", "end_header"]
    lines += [" ".join(map(str, v)) for v in vertices] + [" ".join(map(str, [len(f), *f])) for f in faces]
    path.write_text("\n".join(x for x in lines if x) + "\n")


TRIANGLE = [[0, 0, 0], [10, 0, 0], [0, 10, 0]]


@pytest.mark.parametrize("case, needles", [
    ("garbage", ["cannot read mesh"]),
    ("face out of range", ["faces", "3 vertices"]),
    ("nan vertex", ["NaN or infinite"]),
    ("no faces", ["no vertices or no faces"]),
    ("broken texture png", ["tex.png", "not a readable image"]),
    ("missing texture png", ["tex.png", "file not found"]),
])
def test_broken_model_is_a_one_line_error(tmp_path, case, needles):
    from geo6dpose.mesh import load_ply

    ply = tmp_path / "obj_000001.ply"
    if case == "garbage":
        ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n\x00\x01 nonsense\n")
    elif case == "face out of range":
        _ascii_ply(ply, TRIANGLE, [[0, 1, 7]])
    elif case == "nan vertex":
        _ascii_ply(ply, [[0, 0, 0], ["nan", 0, 0], [0, 10, 0]], [[0, 1, 2]])
    elif case == "no faces":
        _ascii_ply(ply, TRIANGLE, [])
    else:  # as BOP writes textured models (trimesh would log the failure and use a 2x2 default image)
        lines = ["ply", "format ascii 1.0", "comment TextureFile tex.png", "element vertex 3", "property float x",
                 "property float y", "property float z", "property float texture_u", "property float texture_v",
                 "element face 1", "property list uchar int vertex_indices", "end_header",
                 "0 0 0 0 0", "10 0 0 1 0", "0 10 0 0 1", "3 0 1 2"]
        ply.write_text("\n".join(lines) + "\n")
        if case == "broken texture png":
            (tmp_path / "tex.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"0" * 16 + b"IEND\xaeB`\x82")
    with pytest.raises(DataError) as info:
        load_ply(ply)
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and str(tmp_path) in msg, msg
    for n in needles:
        assert n in msg, f"{n!r} not in {msg!r}"
    # nothing else on stderr (trimesh logs failed texture loads, OpenCV warns about broken PNGs);
    # a fresh interpreter, because pytest's logging capture would swallow trimesh's log records
    probe = ("import sys\nfrom geo6dpose.errors import DataError\nfrom geo6dpose.mesh import load_ply\n"
             "try:\n    load_ply(sys.argv[1])\nexcept DataError as e:\n    print(e)\n")
    p = subprocess.run([sys.executable, "-c", probe, str(ply)], capture_output=True, text=True, timeout=120)
    assert p.stdout.strip() == msg and not p.stderr.strip(), p.stderr


# ---- images --------------------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["rgb", "depth", "mask_visib"])
@pytest.mark.parametrize("cut", ["half", "no IEND", "header only", "empty"])
def test_truncated_png_names_the_file(tiny, which, cut):
    name = "000000_000000.png" if which == "mask_visib" else "000000.png"
    png = tiny["scene"] / which / name
    data = png.read_bytes()
    png.write_bytes({"half": data[: len(data) // 2], "no IEND": data[:-12], "header only": data[:33],
                     "empty": b""}[cut])
    ds = BopDataset(tiny["root"], "tiny")
    read = {"rgb": lambda: ds.rgb(1, 0), "depth": lambda: ds.depth(1, 0), "mask_visib": lambda: ds.mask_visib(1, 0, 0)}
    with pytest.raises(DataError) as e:
        read[which]()
    one_line(e.value, name, "truncated" if cut != "empty" else "not a readable image")


def test_garbage_jpeg_and_wrong_channel_counts(tiny):
    scene = tiny["scene"]
    (scene / "rgb" / "000000.png").unlink()
    (scene / "rgb" / "000000.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    ds = BopDataset(tiny["root"], "tiny")
    with pytest.raises(DataError) as e:
        ds.rgb(1, 0)
    one_line(e.value, "000000.jpg", "not a readable image")
    cv2.imwrite(str(scene / "mask_visib" / "000000_000000.png"), np.zeros((H, W, 3), np.uint8))
    with pytest.raises(DataError) as e:
        ds.mask_visib(1, 0, 0)
    one_line(e.value, "000000_000000.png", "single-channel")


# ---- detections of unknown objects, template database metadata ---------------------------------


@pytest.mark.parametrize("protocol", ["cnos-tgt", "cnos-conf"])
def test_detections_of_unknown_objects_are_refused(tiny, protocol):
    raw = json.loads(tiny["det"].read_text())
    other = dict(raw[0], category_id=99, image_id=5)  # an image the targets do not even ask for
    tiny["det"].write_text(json.dumps(raw + [other]))
    with pytest.raises(DataError) as e:
        build_priors(BopDataset(tiny["root"], "tiny"), protocol, detections_path=tiny["det"])
    one_line(e.value, "det.json", "detection 1", "'category_id'", "99", "[1]")
    assert len(load_cnos_detections(tiny["det"])) == 2  # without a dataset to check against, read as is


def small_database(obj_id: int = 1, seed: int = 0) -> TemplateDatabase:
    rng = np.random.default_rng(seed)
    offsets = np.array([0, 3, 5])
    return TemplateDatabase(obj_id, rng.normal(size=(5, 4)).astype(np.float16), rng.normal(size=(5, 3)).astype(np.float32),
                            np.arange(5, dtype=np.int16), offsets, np.tile(np.eye(4), (2, 1, 1)), np.eye(3),
                            PCAProjection(np.zeros(8, np.float32), rng.normal(size=(8, 4)).astype(np.float32),
                                          np.ones(4), 8.0), meta={"config_hash": f"h{seed}"})


@pytest.mark.parametrize("edit,needles", [
    (lambda m: m.pop("obj_id"), ["meta.json", "'obj_id'"]),
    (lambda m: m.update(obj_id="1"), ["meta.json", "'obj_id'", "integer"]),
])
def test_template_database_meta_errors(tmp_path, edit, needles):
    folder = small_database().save(tmp_path / "obj_000001")
    meta = json.loads((folder / "meta.json").read_text())
    edit(meta)
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(DataError) as e:
        TemplateDatabase.load(folder)
    one_line(e.value, *needles)


def test_template_database_truncated_or_missing_array(tmp_path):
    folder = small_database().save(tmp_path / "obj_000001")
    npy = folder / "descriptors.npy"
    npy.write_bytes(npy.read_bytes()[:50])
    with pytest.raises(DataError) as e:
        TemplateDatabase.load(folder)
    one_line(e.value, "descriptors.npy", "corrupt")
    small_database().save(folder)
    (folder / "offsets.npy").unlink()
    with pytest.raises(DataError) as e:
        TemplateDatabase.load(folder)
    one_line(e.value, "offsets.npy", "not found")


# ---- atomic outputs ------------------------------------------------------------------------------


def _leftovers(folder: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


class _HalfThenInterrupt:
    """File proxy: the first write puts half of its data into the real file, then Ctrl-C."""

    def __init__(self, f, seen: list):
        self.f, self.seen = f, seen

    def write(self, data):
        self.f.write(data[: len(data) // 2])
        self.f.flush()
        self.seen.append(Path(self.f.name).stat().st_size)  # the temp file really holds a half
        raise KeyboardInterrupt


def _interrupting_atomic_write(seen: list):
    @contextlib.contextmanager
    def fake(path, mode="w", **kw):
        with gio.atomic_write(path, mode, **kw) as f:
            yield _HalfThenInterrupt(f, seen)
    return fake


ROWS = [PoseEstimate(1, 0, 1, 0.5, np.eye(3), np.array([1.0, 2.0, 3.0]), 0.2)]


@pytest.mark.parametrize("previous", [False, True])
def test_interrupted_result_csv_leaves_previous_or_nothing(tmp_path, monkeypatch, previous):
    path = tmp_path / "m_lmo-test.csv"
    if previous:
        write_results_csv(path, ROWS)
    before = path.read_bytes() if previous else None
    seen = []
    monkeypatch.setattr(bop_results, "atomic_write", _interrupting_atomic_write(seen))
    with pytest.raises(KeyboardInterrupt):
        write_results_csv(path, ROWS * 3)
    assert seen and seen[0] > 0
    if previous:
        assert path.read_bytes() == before and len(read_results_csv(path)) == 1
    else:
        assert not path.exists()
    assert _leftovers(tmp_path, {path.name}) == []


def test_interrupted_detections_leave_previous(tmp_path, monkeypatch):
    from geo6dpose.bop import detections as dmod

    mask = np.zeros((6, 5), bool)
    mask[1:3, 2:4] = True
    dets = [Detection(1, 0, 1, 0.9, np.array([2.0, 1, 2, 2]), mask, 0.1)]
    for name in ("d.json", "d.json.gz"):
        path = tmp_path / name
        save_cnos_detections(path, dets)
        before = path.read_bytes()
        seen = []
        monkeypatch.setattr(dmod, "atomic_write", _interrupting_atomic_write(seen))
        with pytest.raises(KeyboardInterrupt):
            save_cnos_detections(path, dets * 4)
        monkeypatch.undo()
        assert seen and path.read_bytes() == before
    assert _leftovers(tmp_path, {"d.json", "d.json.gz"}) == []


class _Bomb(dict):
    """A JSON object whose serialisation is interrupted after the encoder has written a part."""

    def __init__(self, folder: Path, seen: list):
        super().__init__(x=1)
        self.folder, self.seen = folder, seen

    def items(self):
        self.seen.extend(p.stat().st_size for p in self.folder.iterdir() if p.name.endswith(".tmp"))
        raise KeyboardInterrupt


@pytest.mark.parametrize("previous", [False, True])
def test_interrupted_write_json_leaves_previous_or_nothing(tmp_path, previous):
    path = tmp_path / "scores_bop19.json"
    if previous:
        gio.write_json(path, {"ar": 0.5})
    seen = []
    with pytest.raises(KeyboardInterrupt):
        gio.write_json(path, {"images": list(range(5000)), "later": _Bomb(tmp_path, seen)})
    assert len(seen) == 1 and seen[0] > 0  # interrupted with a partly written temp file
    assert (json.loads(path.read_text()) == {"ar": 0.5}) if previous else not path.exists()
    assert _leftovers(tmp_path, {path.name}) == []
    with pytest.raises(TypeError):  # an ordinary error mid-way: the same
        gio.write_json(path, {"images": list(range(5000)), "bad": object()})
    assert _leftovers(tmp_path, {path.name}) == []


def _fail_on_call(n: int, real, exc=KeyboardInterrupt):
    calls = []

    def wrapped(*a, **kw):
        calls.append(a)
        if len(calls) == n:
            raise exc
        return real(*a, **kw)
    return wrapped, calls


@pytest.mark.parametrize("where", ["third array", "meta.json", "after rename aside", "moving in"])
def test_interrupted_database_save_keeps_the_previous_database(tmp_path, monkeypatch, where):
    folder = tmp_path / "obj_000001"
    small_database(seed=0).save(folder)
    if where == "third array":
        fake, calls = _fail_on_call(3, np.save)
        monkeypatch.setattr(dbmod.np, "save", fake)
    elif where == "meta.json":
        fake, calls = _fail_on_call(1, dbmod.write_json)
        monkeypatch.setattr(dbmod, "write_json", fake)
    else:  # os.replace: 1st moves the old database aside, 2nd moves the new one in
        import os

        def fake_replace(src, dst, _real=os.replace, _n=[0]):
            _n[0] += 1
            if where == "after rename aside" and _n[0] == 2:
                raise KeyboardInterrupt
            if where == "moving in" and _n[0] == 2:  # the rename itself fails (e.g. disk full)
                raise OSError(28, "No space left on device")
            return _real(src, dst)
        import geo6dpose.io as io_mod  # where the folder swap lives (atomic_folder)

        monkeypatch.setattr(io_mod.os, "replace", fake_replace)
        calls = [1]
    with pytest.raises((KeyboardInterrupt, OSError)):
        small_database(seed=1).save(folder)
    monkeypatch.undo()
    assert calls
    back = TemplateDatabase.load(folder)
    assert back.meta["config_hash"] == "h0"  # the previous, complete database
    np.testing.assert_array_equal(back.descriptors, small_database(seed=0).descriptors)
    assert _leftovers(tmp_path, {folder.name}) == []
    # and a save that is not interrupted replaces it
    small_database(seed=1).save(folder)
    assert TemplateDatabase.load(folder).meta["config_hash"] == "h1"
    assert _leftovers(tmp_path, {folder.name}) == []


def test_interrupted_first_database_save_leaves_nothing(tmp_path, monkeypatch):
    fake, _ = _fail_on_call(2, np.save)
    monkeypatch.setattr(dbmod.np, "save", fake)
    with pytest.raises(KeyboardInterrupt):
        small_database().save(tmp_path / "obj_000001")
    assert _leftovers(tmp_path, set()) == []
