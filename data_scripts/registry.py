"""The one registry of every remote file the project uses: where it is, how big, its hash, its
licence, what it is and where it lands.

Sources (checked when this file was written):

* BOP datasets: Hugging Face mirror ``https://huggingface.co/datasets/bop-benchmark/<name>``,
  with the older BOP server ``https://bop.felk.cvut.cz/media/data/bop_datasets/`` as fallback.
  File names follow BOP's download instructions (``<name>_base.zip``, ``<name>_models.zip``,
  ``<name>_test_bop19.zip``; T-LESS and HB ship ``*_test_primesense_bop19.zip``).
* CNOS default detections (BOP'23 unseen-object task, FastSAM variant, used by FoundPose and the
  paper): one JSON per dataset in ``bop-benchmark/bop_extra``, the same files as BOP's
  ``bop23_default_detections_for_task4.zip``.
* DINOv2 official checkpoints from ``dl.fbaipublicfiles.com``; DINOv3 is gated (licence
  acceptance on Hugging Face or Meta's form), so it has no public URL here.

``size`` and ``sha256`` are exact values or ``None``. BOP does not publish hashes; where a
Hugging Face LFS pointer (which carries the sha256 and byte size) or another public record was
found, ``provenance`` says which. A ``None`` hash is recorded on first download in
``<root>/.geo6d_hashes.json`` and verified on every later download (see ``download.py``).

Test-only overrides (the rehearsal, ``tests/test_rehearsal.py``, against
``data_scripts/fake_bop_server.py`` on 127.0.0.1; never set them otherwise):

* ``GEO6D_URL_BASE=http://127.0.0.1:PORT``: every URL ``https://HOST/PATH`` becomes
  ``BASE/HOST/PATH`` (:func:`rebase`), so the host and the path of each file are still checked;
* ``GEO6D_TEST_HASHES=manifest.json``: ``{file name: {size, sha256}}`` replaces the registry's
  size and sha256 of the files it names (the published values belong to the real archives); the
  downloads are verified against those values as usual.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, replace
from pathlib import Path
from urllib.parse import urlsplit

from geo6dpose.bop.dataset import DATASET_SPECS, DatasetSpec
from geo6dpose.errors import ConfigError
from geo6dpose.paths import (  # noqa: F401 (re-exported)
    DEFAULT_DATASETS_ROOT, REPO, datasets_root, detections_path, detections_relpath, weights_dir)

HF = "https://huggingface.co/datasets/bop-benchmark"
BOP_SERVER = "https://bop.felk.cvut.cz/media/data/bop_datasets"
CNOS_HF = f"{HF}/bop_extra/resolve/main/default_detections/classic_bop23_model_based_unseen/cnos-fastsam"
DINOV2_URL = "https://dl.fbaipublicfiles.com/dinov2"


NOT_PUBLISHED = "sha256 not published by BOP; recorded on first download"
URL_BASE_ENV = "GEO6D_URL_BASE"  # test only: serve every URL from a local server
TEST_HASHES_ENV = "GEO6D_TEST_HASHES"  # test only: sizes/hashes of the local server's files


@dataclass(frozen=True)
class DatasetDownload:
    """What downloading a BOP core dataset adds to its :class:`geo6dpose.bop.dataset.DatasetSpec`
    (folders, title, targets: read from the spec, never repeated here).

    Attributes:
        name: BOP short name (``lmo``).
        licence: dataset licence as the BOP website / HF dataset card states it.
    """

    name: str
    licence: str

    @property
    def spec(self) -> DatasetSpec:
        return DATASET_SPECS[self.name]

    @property
    def title(self) -> str:
        return self.spec.title

    @property
    def test_split(self) -> str:
        """Folder of the BOP'19 test images (``test`` or ``test_primesense``)."""
        return "test" + (f"_{self.spec.split_type}" if self.spec.split_type else "")

    @property
    def image_dirs(self) -> tuple[str, ...]:
        """Per-scene image folders of that split (ITODD is grey-scale)."""
        return (self.spec.modality, "depth")

    @property
    def models_dir(self) -> str:
        """Model folder the models archive installs and the library renders from (T-LESS ships
        ``models_cad/``, ``models_eval/`` and ``models_reconst/``, no ``models/``)."""
        return self.spec.models


@dataclass(frozen=True)
class RemoteFile:
    """One downloadable file.

    Attributes:
        key: unique id (``lmo/models``, ``detections/lmo``, ``weights/dinov2_vitb14``).
        filename: name of the downloaded file.
        urls: primary URL first, then mirrors; empty when the file is gated.
        size: exact byte size (verified) or ``None`` when unknown here.
        sha256: hex digest (verified) or ``None`` when not published.
        provenance: where ``size``/``sha256`` come from.
        licence: licence of the content.
        what: one line on what the file holds.
        kind: ``zip`` (extracted into ``dest``) or ``file`` (stored at ``dest``).
        dest: path relative to the root it belongs to (datasets root or weights dir).
        approx_size: bytes for the dry-run total when ``size`` is unknown (``None``: unknown).
        gated: how to obtain the file by hand when it has no public URL.
        marker: path relative to the root whose presence means the content is installed
            (``None``: ``dest`` itself).
    """

    key: str
    filename: str
    urls: tuple[str, ...]
    size: int | None
    sha256: str | None
    provenance: str
    licence: str
    what: str
    kind: str
    dest: str
    approx_size: int | None = None
    gated: str | None = None
    marker: str | None = None

    @property
    def marker_path(self) -> str:
        return self.marker or self.dest

    @property
    def url(self) -> str | None:
        return self.urls[0] if self.urls else None

    @property
    def expected_bytes(self) -> int | None:
        return self.size if self.size is not None else self.approx_size


#: The licence of each core dataset (the rest of its facts: DATASET_SPECS), in the paper's order.
DATASETS: dict[str, DatasetDownload] = {
    d.name: d
    for d in (
        DatasetDownload("lmo", "CC BY-SA 4.0"),
        DatasetDownload("tless", "CC BY 4.0"),
        DatasetDownload("tudl", "CC BY-SA 4.0"),
        DatasetDownload("icbin", "CC BY-SA 4.0"),
        DatasetDownload("itodd", "CC BY-NC-SA 4.0"),
        DatasetDownload("hb", "CC0 1.0"),
        DatasetDownload("ycbv", "MIT"),
    )
}
assert list(DATASETS) == list(DATASET_SPECS), "one licence per core dataset, in the spec's order"

# (size, sha256, provenance) per archive where a public record exists; everything else is
# (None, None, NOT_PUBLISHED). HF LFS pointers give both the size and the sha256 of the blob.
_KNOWN: dict[str, tuple[int | None, str | None, str]] = {
    "lmo_base.zip": (5_684, None, "size: public downloader record of the HF file; " + NOT_PUBLISHED),
    "lmo_models.zip": (5_367_178, None, "size: public downloader record of the HF file; " + NOT_PUBLISHED),
    "lmo_test_bop19.zip": (
        117_550_985,
        "42d7a15f317476ca3980ee7ec0344b691cbadc796835f0b14f72c89a1dcec421",
        "size + sha256: public download record of the HF file (not published by BOP)",
    ),
    "tless_base.zip": (
        49_597,
        "dd70ca884b7c471a530a952f70c5ab2c212f3d2c2f371be86397442b97d70a7e",
        "size + sha256: HF LFS pointer, bop-benchmark/tless commit e1895e6",
    ),
    "tless_models.zip": (
        None,
        "6a29c59766b8d2af05e62e71739f0ca7243ad81bc3c7f9a24925504a8cb37928",
        "sha256: HF LFS pointer, bop-benchmark/tless commit 6222b82 (size shown as 33.5 MB)",
    ),
    "tudl_models.zip": (
        2_484_229,
        "e649682d78d8e1ea463633cd09421b49b43600b32d84587eec3bcbe4a63e6a0f",
        "size + sha256: HF LFS pointer, bop-benchmark/tudl commit 443d27a",
    ),
}

# Approximate sizes (bytes) for the dry-run total where the exact size is unknown, with source.
_APPROX: dict[str, int] = {
    "tless_models.zip": 33_500_000,  # HF file page
    "ycbv_models.zip": 524_000_000,  # BOP website, as quoted in public READMEs
    "ycbv_test_bop19.zip": 660_000_000,  # BOP website, as quoted in public READMEs
}


def _archive(ds: DatasetDownload, part: str, filename: str, what: str, marker: str) -> RemoteFile:
    size, sha, prov = _KNOWN.get(filename, (None, None, NOT_PUBLISHED))
    return RemoteFile(
        key=f"{ds.name}/{part}",
        filename=filename,
        urls=(f"{HF}/{ds.name}/resolve/main/{filename}", f"{BOP_SERVER}/{filename}"),
        size=size,
        sha256=sha,
        provenance=prov,
        licence=ds.licence,
        what=what,
        kind="zip",
        dest=ds.name,
        approx_size=_APPROX.get(filename, size),
        marker=f"{ds.name}/{marker}",
    )


def _test_archive_name(ds: DatasetDownload) -> str:
    suffix = "_primesense" if ds.test_split == "test_primesense" else ""
    return f"{ds.name}_test{suffix}_bop19.zip"


def dataset_files(name: str) -> tuple[RemoteFile, ...]:
    """The three archives of a BOP dataset: base (cameras, ``test_targets_bop19.json``), models,
    BOP'19 test images. All extract into ``<root>/<name>/``."""
    ds = dataset(name)
    return tuple(_test_overrides(f) for f in (
        _archive(ds, "base", f"{ds.name}_base.zip", f"{ds.title}: camera, dataset info, test_targets_bop19.json",
                 "test_targets_bop19.json"),
        _archive(ds, "models", f"{ds.name}_models.zip",
                 f"{ds.title}: CAD models (mm) in {ds.models_dir}/, models_eval, models_info.json",
                 f"{ds.models_dir}/models_info.json"),
        _archive(ds, "test", _test_archive_name(ds), f"{ds.title}: BOP'19 test images ({ds.test_split}/)"
                 f"{'' if ds.name in ('hb', 'itodd') else ' with GT'}", ds.test_split),
    ))


# CNOS (FastSAM) default detections of the BOP'23 unseen-object tasks: one file per dataset;
# the uuid is part of BOP's published file name.
_CNOS_UUIDS = {
    "lmo": "3cb298ea-e2eb-4713-ae9e-5a7134c5da0f",
    "tless": "8ca61cb0-4472-4f11-bce7-1362a12d396f",
    "tudl": "c48a2a95-1b41-4a51-9920-a667cb3d7149",
    "icbin": "f21a9faf-7ef2-4325-885f-f4b6460f4432",
    "itodd": "df32d45b-301c-4fc9-8769-797904dd9325",
    "hb": "db836947-020a-45bd-8ec5-c95560b68011",
    "ycbv": "f4f2127c-6f59-447c-95b3-28e1e591f1a1",
}
_CNOS_SIZES = {"lmo": 12_183_654}  # public downloader record of the HF file


def detection_file(name: str) -> RemoteFile:
    """CNOS-FastSAM default detections of one dataset (COCO-RLE masks, scores, times).

    Stored at ``<root>/detections/cnos-fastsam/cnos-fastsam_<name>-test.json``.
    """
    ds = dataset(name)
    filename = f"cnos-fastsam_{ds.name}-test_{_CNOS_UUIDS[ds.name]}.json"
    size = _CNOS_SIZES.get(ds.name)
    return _test_overrides(RemoteFile(
        key=f"detections/{ds.name}",
        filename=filename,
        urls=(f"{CNOS_HF}/{filename}",),
        size=size,
        sha256=None,
        provenance=("size: public downloader record of the HF file; " if size else "") + NOT_PUBLISHED,
        licence="BOP extra licence (bop-benchmark/bop_extra); detections by CNOS (MIT code)",
        what=f"CNOS-FastSAM default detections, BOP'23 unseen task, {ds.title} test",
        kind="file",
        dest=detections_relpath(ds.name),
        approx_size=size,
    ))


# DINOv2: official checkpoints (Apache-2.0). Sizes are unknown here; the approximation is the
# parameter count times 4 bytes (fp32): S 22M, B 86M, L 304M, g 1.1B.
_DINOV2_PARAMS = {"vits14": 22_000_000, "vitb14": 86_000_000, "vitl14": 304_000_000, "vitg14": 1_100_000_000}
# DINOv3 (gated): Hugging Face hub ids of the LVD-1689M pretrained ViTs.
_DINOV3_HUB = {
    "dinov3_vits16": "facebook/dinov3-vits16-pretrain-lvd1689m",
    "dinov3_vitb16": "facebook/dinov3-vitb16-pretrain-lvd1689m",
}
_DINOV3_PARAMS = {"dinov3_vits16": 22_000_000, "dinov3_vitb16": 86_000_000}


def _dinov2(arch: str, reg: bool) -> RemoteFile:
    name = f"dinov2_{arch}" + ("_reg" if reg else "")
    official = f"dinov2_{arch}" + ("_reg4" if reg else "") + "_pretrain.pth"
    return RemoteFile(
        key=f"weights/{name}",
        filename=official,
        urls=(f"{DINOV2_URL}/dinov2_{arch}/{official}",),
        size=None,
        sha256=None,
        provenance="sha256 not published by Meta (no hash in the file name); recorded on first download",
        licence="Apache-2.0",
        what=f"DINOv2 {arch}{' with 4 registers' if reg else ''}, official pretrained checkpoint",
        kind="file",
        dest=f"{name}_pretrain.pth",
        approx_size=4 * _DINOV2_PARAMS[arch],
    )


def _dinov3(name: str) -> RemoteFile:
    hub = _DINOV3_HUB[name]
    return RemoteFile(
        key=f"weights/{name}",
        filename=name,
        urls=(),
        size=None,
        sha256=None,
        provenance="gated: no public URL or hash",
        licence="DINOv3 License (Meta), accepted per user on Hugging Face",
        what=f"DINOv3 {name.split('_')[1]} (LVD-1689M), Hugging Face format",
        kind="dir",
        dest=name,
        approx_size=4 * _DINOV3_PARAMS[name],
        gated=(
            f"DINOv3 is gated: accept the licence at https://huggingface.co/{hub}, then run "
            f"`huggingface-cli download {hub} --local-dir DIR` and pass "
            f"`--weights {name} --weights-src DIR` (or set the backbone's weights to DIR)"
        ),
    )


WEIGHTS: dict[str, RemoteFile] = {
    f.key.split("/", 1)[1]: f
    for f in [_dinov2(a, r) for a in _DINOV2_PARAMS for r in (False, True)]
    + [_dinov3(n) for n in _DINOV3_HUB]
}


def dataset(name: str) -> DatasetDownload:
    try:
        return DATASETS[name]
    except KeyError:
        raise ConfigError(f"unknown dataset '{name}'; known: {' '.join(DATASETS)}") from None


def weights_file(name: str) -> RemoteFile:
    try:
        return _test_overrides(WEIGHTS[name])
    except KeyError:
        raise ConfigError(f"unknown backbone weights '{name}'; known: {' '.join(WEIGHTS)}") from None


def weights_path(name: str) -> Path:
    """Local checkpoint of backbone ``name``: ``<weights_dir>/<name>_pretrain.pth`` (DINOv2) or
    the Hugging Face-format folder ``<weights_dir>/<name>`` (DINOv3)."""
    return weights_dir() / weights_file(name).dest


def all_files() -> tuple[RemoteFile, ...]:
    """Every registered file (datasets, detections, weights), for documentation and checks."""
    files = [f for d in DATASETS for f in dataset_files(d)]
    files += [detection_file(d) for d in DATASETS]
    return tuple(files) + tuple(weights_file(w) for w in WEIGHTS)


def rebase(url: str) -> str:
    """``url`` unchanged, or ``$GEO6D_URL_BASE/<host>/<path>`` when that test-only variable is set."""
    base = os.environ.get(URL_BASE_ENV)
    if not base:
        return url
    u = urlsplit(url)
    return f"{base.rstrip('/')}/{u.netloc}{u.path}"


def _test_overrides(rf: RemoteFile) -> RemoteFile:
    """``rf`` with the test-only overrides of the module docstring applied (none when unset)."""
    if not (os.environ.get(URL_BASE_ENV) or os.environ.get(TEST_HASHES_ENV)):
        return rf
    rf = replace(rf, urls=tuple(rebase(u) for u in rf.urls))
    manifest = os.environ.get(TEST_HASHES_ENV)
    if manifest:
        try:
            entries = json.loads(Path(manifest).read_text())
        except (OSError, ValueError) as e:
            raise ConfigError(f"{TEST_HASHES_ENV}={manifest}: unreadable test manifest ({e})") from None
        e = entries.get(rf.filename)
        if e is not None:
            rf = replace(rf, size=int(e["size"]), sha256=str(e["sha256"]), approx_size=int(e["size"]),
                         provenance=f"test manifest {manifest} (not the published file)")
    return rf
