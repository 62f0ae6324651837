"""The real download path against a local HTTP server on 127.0.0.1 (no internet needed).

The server (http.server in a thread, started and stopped by the fixture) honours Range requests,
logs every request with its Range header, and can misbehave per path: drop the connection half
way through the first transfer, or answer 500.
"""
from __future__ import annotations

import dataclasses
import hashlib
import http.server
import io
import json
import re
import stat
import threading
import zipfile
from pathlib import Path

import pytest

from geo6dpose.errors import DataError, Geo6DError, WeightsError

from data_scripts import fetch, registry
from data_scripts.download import (
    HASH_CACHE,
    DownloadError,
    RetryPolicy,
    VerificationError,
    download,
    extract_zip,
    install,
)

FAST = RetryPolicy(attempts=3, backoff_s=0.001, timeout_s=5.0)


class _Handler(http.server.BaseHTTPRequestHandler):
    server: "_Server"

    def log_message(self, *args):  # keep test output clean
        pass

    def do_GET(self):
        srv = self.server
        with srv.lock:
            srv.requests.append((self.path, self.headers.get("Range")))
            n_before = sum(p == self.path for p, _ in srv.requests) - 1
        mode = srv.modes.get(self.path, "ok")
        if mode == "500" or (mode == "500x2" and n_before < 2):
            self.send_error(500, "Internal Server Error")
            return
        if self.path not in srv.files:
            self.send_error(404, "Not Found")
            return
        body = srv.files[self.path]
        start = 0
        m = re.fullmatch(r"bytes=(\d+)-", self.headers.get("Range") or "")
        if m:
            start = int(m.group(1))
            if start >= len(body):
                self.send_error(416, "Range Not Satisfiable")
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(body) - 1}/{len(body)}")
        else:
            self.send_response(200)
        self.send_header("Content-Length", str(len(body) - start))
        self.send_header("Accept-Ranges", "bytes")
        self.end_headers()
        if mode == "truncate" and n_before == 0:
            self.wfile.write(body[: len(body) // 2])
            self.wfile.flush()
            self.close_connection = True  # drop the connection half way
            return
        self.wfile.write(body[start:])


class _Server(http.server.ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self):
        super().__init__(("127.0.0.1", 0), _Handler)
        self.files: dict[str, bytes] = {}
        self.modes: dict[str, str] = {}
        self.requests: list[tuple[str, str | None]] = []
        self.lock = threading.Lock()

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}{path}"

    def count(self, path: str | None = None) -> int:
        return sum(path is None or p == path for p, _ in self.requests)


@pytest.fixture
def server():
    srv = _Server()
    thread = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    try:
        yield srv
    finally:
        srv.shutdown()
        srv.server_close()
        thread.join(timeout=5)


def make_zip(members: dict[str, bytes]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in members.items():
            zf.writestr(name, data)
    return buf.getvalue()


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def payload(n: int = 300_000, seed: int = 0) -> bytes:
    # Incompressible-ish bytes so a half transfer is really half of the file.
    return b"".join(hashlib.sha256(f"{seed}-{i}".encode()).digest() for i in range(n // 32 + 1))[:n]


# --- download ------------------------------------------------------------------------------------


def test_download_verifies_and_renames_atomically(server, tmp_path):
    data = payload()
    server.files["/f.bin"] = data
    dest = tmp_path / "sub" / "f.bin"
    digest = download(server.url("/f.bin"), dest, size=len(data), sha256=sha(data), retry=FAST, progress=False)
    assert digest == sha(data)
    assert dest.read_bytes() == data
    assert list(dest.parent.iterdir()) == [dest]  # no .part left


def test_truncated_transfer_resumes_with_range(server, tmp_path):
    data = payload()
    server.files["/big.zip"] = data
    server.modes["/big.zip"] = "truncate"
    sleeps = []
    dest = tmp_path / "big.zip"
    download(server.url("/big.zip"), dest, size=len(data), sha256=sha(data), retry=FAST, progress=False,
             sleep=sleeps.append)
    assert dest.read_bytes() == data
    (first, r1), (second, r2) = server.requests
    assert r1 is None
    assert r2 == f"bytes={len(data) // 2}-"  # resumed where the dropped transfer stopped
    assert sleeps == [FAST.delay(0)]


def test_existing_part_file_is_resumed(server, tmp_path):
    data = payload(seed=1)
    server.files["/p.bin"] = data
    dest = tmp_path / "p.bin"
    (tmp_path / "p.bin.part").write_bytes(data[:1000])
    download(server.url("/p.bin"), dest, sha256=sha(data), retry=FAST, progress=False)
    assert dest.read_bytes() == data
    assert server.requests == [("/p.bin", "bytes=1000-")]


def test_server_errors_are_retried_with_backoff_then_fail_clearly(server, tmp_path):
    server.files["/x"] = b"abc"
    server.modes["/x"] = "500"
    sleeps = []
    with pytest.raises(DownloadError, match=r"giving up after 3 attempts \(last: HTTP 500") as exc:
        download(server.url("/x"), tmp_path / "x", retry=FAST, progress=False, sleep=sleeps.append)
    assert server.url("/x") in str(exc.value)
    assert server.count("/x") == 3
    assert sleeps == [0.001, 0.002]  # exponential backoff
    assert not (tmp_path / "x").exists()


def test_transient_server_errors_recover(server, tmp_path):
    server.files["/y"] = b"hello"
    server.modes["/y"] = "500x2"
    download(server.url("/y"), tmp_path / "y", sha256=sha(b"hello"), retry=FAST, progress=False, sleep=lambda s: None)
    assert (tmp_path / "y").read_bytes() == b"hello"
    assert server.count("/y") == 3


def test_client_errors_are_not_retried(server, tmp_path):
    with pytest.raises(DownloadError, match="HTTP 404"):
        download(server.url("/missing"), tmp_path / "m", retry=FAST, progress=False)
    assert server.count() == 1


def test_connection_refused_gives_clear_error(tmp_path):
    srv = _Server()  # bound, then closed: nothing listens on that port any more
    url = srv.url("/gone")
    srv.server_close()
    with pytest.raises(DownloadError, match="giving up after 3 attempts"):
        download(url, tmp_path / "g", retry=FAST, progress=False, sleep=lambda s: None)


@pytest.mark.parametrize("what", ["sha256", "size"])
def test_bad_download_is_deleted(server, tmp_path, what):
    data = payload(1000)
    server.files["/c"] = data
    kwargs = {"sha256": sha(b"something else")} if what == "sha256" else {"size": len(data) + 1}
    with pytest.raises(VerificationError, match="sha256 mismatch" if what == "sha256" else "expected 1001 bytes"):
        download(server.url("/c"), tmp_path / "c", retry=FAST, progress=False, **kwargs)
    assert list(tmp_path.iterdir()) == []


# --- extraction ----------------------------------------------------------------------------------


def test_extract_unwraps_dataset_folder_and_merges(tmp_path):
    a = tmp_path / "a.zip"
    a.write_bytes(make_zip({"lmo/camera.json": b"{}", "lmo/test_targets_bop19.json": b"[]"}))
    b = tmp_path / "b.zip"
    b.write_bytes(make_zip({"models/models_info.json": b"{}", "models/obj_000001.ply": b"ply"}))
    dest = tmp_path / "root" / "lmo"
    extract_zip(a, dest)
    extract_zip(b, dest)
    files = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert files == ["camera.json", "models/models_info.json", "models/obj_000001.ply", "test_targets_bop19.json"]
    assert [p.name for p in dest.parent.iterdir()] == ["lmo"]  # temporary folder gone


@pytest.mark.parametrize("member", ["../evil.txt", "/abs.txt", "models/../../evil.txt", "C:/win.txt", "a\\..\\b"])
def test_extract_rejects_escaping_members(tmp_path, member):
    arch = tmp_path / "bad.zip"
    arch.write_bytes(make_zip({"models/ok.txt": b"ok", member: b"evil"}))
    dest = tmp_path / "root" / "lmo"
    with pytest.raises(DataError, match="escape"):
        extract_zip(arch, dest)
    assert not dest.exists()
    assert not any(p.name in ("evil.txt", "abs.txt", "win.txt") for p in tmp_path.rglob("*"))
    assert [p.name for p in (tmp_path / "root").iterdir()] == []


def test_extract_rejects_symlinks(tmp_path):
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        info = zipfile.ZipInfo("models/link")
        info.external_attr = (stat.S_IFLNK | 0o777) << 16
        zf.writestr(info, "/etc/passwd")
    arch = tmp_path / "link.zip"
    arch.write_bytes(buf.getvalue())
    with pytest.raises(DataError, match="symbolic link"):
        extract_zip(arch, tmp_path / "out" / "lmo")


def test_extract_rejects_non_zip(tmp_path):
    arch = tmp_path / "no.zip"
    arch.write_bytes(b"not a zip")
    with pytest.raises(DataError, match="not a valid zip"):
        extract_zip(arch, tmp_path / "lmo")


# --- install / fetch end to end ------------------------------------------------------------------


def _fake_lmo(server: _Server, base_sha: bool = False) -> tuple[registry.RemoteFile, ...]:
    """The registry's LM-O archives, served locally; base with a published hash if asked."""
    zips = {
        "base": make_zip({"lmo/camera.json": b'{"fx": 572.4}', "lmo/test_targets_bop19.json": b"[]"}),
        "models": make_zip({"models/models_info.json": b"{}", "models/obj_000001.ply": payload(5000, 2)}),
        "test": make_zip({"test/000002/scene_gt.json": b"{}", "test/000002/rgb/000003.png": payload(20000, 3)}),
    }
    files = []
    for rf in registry.dataset_files("lmo"):
        part = rf.key.split("/")[1]
        server.files[f"/{rf.filename}"] = zips[part]
        published = sha(zips[part]) if (part == "base" and base_sha) else None
        files.append(dataclasses.replace(rf, urls=(server.url(f"/{rf.filename}"),), size=len(zips[part]),
                                         sha256=published))
    return tuple(files)


def test_fetch_extracts_bop_layout_records_hashes_and_rerun_fetches_nothing(server, tmp_path, monkeypatch):
    files = _fake_lmo(server, base_sha=True)
    monkeypatch.setattr(registry, "dataset_files", lambda name: files)
    root = tmp_path / "bop"
    items = fetch.plan(["lmo"], False, [], root, tmp_path / "w")
    assert [it.action for it in items] == ["fetch"] * 3
    fetch.run(items, retry=FAST, progress=False)

    lmo = root / "lmo"
    assert (lmo / "camera.json").read_bytes() == b'{"fx": 572.4}'
    assert (lmo / "models" / "models_info.json").is_file()
    assert (lmo / "test" / "000002" / "rgb" / "000003.png").read_bytes() == payload(20000, 3)
    assert sorted(p.name for p in root.iterdir()) == [HASH_CACHE, "lmo"]  # archives and temp dirs gone
    cache = json.loads((root / HASH_CACHE).read_text())
    for rf in files:
        assert cache[rf.key]["sha256"] == sha(server.files[f"/{rf.filename}"])
    assert cache["lmo/base"]["source"] == "registry"
    assert cache["lmo/models"]["source"] == "recorded on first download"

    n = server.count()
    again = fetch.plan(["lmo"], False, [], root, tmp_path / "w")
    assert [it.action for it in again] == ["cached"] * 3
    fetch.run(again, retry=FAST, progress=False)
    assert server.count() == n  # nothing fetched again


def test_recorded_hash_is_verified_on_later_downloads(server, tmp_path):
    files = _fake_lmo(server)
    root = tmp_path / "bop"
    install(files[1], root, retry=FAST, progress=False, log=lambda s: None)
    recorded = json.loads((root / HASH_CACHE).read_text())["lmo/models"]["sha256"]
    # Upstream bytes change (same size) and the local copy is lost: the recorded hash catches it.
    server.files[f"/{files[1].filename}"] = make_zip({"models/models_info.json": b"[]",
                                                      "models/obj_000001.ply": payload(5000, 2)})
    assert len(server.files[f"/{files[1].filename}"]) == files[1].size
    (root / "lmo" / "models" / "models_info.json").unlink()
    with pytest.raises(VerificationError, match=f"expected {recorded}"):
        install(files[1], root, retry=FAST, progress=False, log=lambda s: None)


def test_corrupted_archive_leaves_nothing_behind(server, tmp_path):
    rf = _fake_lmo(server)[2]
    good = server.files[f"/{rf.filename}"]
    rf = dataclasses.replace(rf, sha256=sha(good))
    corrupted = bytearray(good)
    corrupted[len(corrupted) // 2] ^= 0xFF
    server.files[f"/{rf.filename}"] = bytes(corrupted)
    root = tmp_path / "bop"
    with pytest.raises(VerificationError, match="sha256 mismatch.*deleted") as exc:
        install(rf, root, retry=FAST, progress=False, log=lambda s: None)
    assert rf.url in str(exc.value)
    leftovers = list(root.rglob("*")) if root.exists() else []
    assert leftovers == []  # no .part, no archive, no dataset folder, no hash record


def test_mirror_is_used_when_primary_fails(server, tmp_path):
    server.files["/mirror/f.json"] = b"[1]"
    server.modes["/primary/f.json"] = "500"
    rf = dataclasses.replace(registry.detection_file("lmo"), urls=(server.url("/primary/f.json"),
                                                                  server.url("/mirror/f.json")), size=3)
    res = install(rf, tmp_path, retry=dataclasses.replace(FAST, attempts=2), progress=False, log=lambda s: None)
    assert res.path == registry.detections_path(tmp_path, "lmo")
    assert res.path.read_bytes() == b"[1]"
    assert server.count("/primary/f.json") == 2 and server.count("/mirror/f.json") == 1


def test_present_dataset_is_skipped_without_requests(server, tmp_path, monkeypatch):
    files = _fake_lmo(server)
    monkeypatch.setattr(registry, "dataset_files", lambda name: files)
    lmo = tmp_path / "lmo"
    (lmo / "models").mkdir(parents=True)
    (lmo / "models" / "models_info.json").write_text("{}")
    (lmo / "test" / "000002").mkdir(parents=True)
    items = fetch.plan(["lmo"], False, [], tmp_path, tmp_path / "w")
    assert [it.action for it in items] == ["fetch", "present", "present"]  # base still missing
    (lmo / "test_targets_bop19.json").write_text("[]")
    items = fetch.plan(["lmo"], False, [], tmp_path, tmp_path / "w")
    fetch.run(items, retry=FAST, progress=False)
    assert server.count() == 0


# --- CLI: dry run, errors, weights ---------------------------------------------------------------


def test_dry_run_lists_official_urls_sizes_hashes_and_total(tmp_path, capsys):
    assert fetch.main(["--datasets", "lmo", "--detections", "--dry-run", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for rf in registry.dataset_files("lmo") + (registry.detection_file("lmo"),):
        assert rf.url in out and f"({rf.size} bytes)" in out
    assert "https://huggingface.co/datasets/bop-benchmark/lmo/resolve/main/lmo_test_bop19.zip" in out
    assert "https://bop.felk.cvut.cz/media/data/bop_datasets/lmo_models.zip" in out
    assert registry.dataset_files("lmo")[2].sha256 in out
    assert "sha256 not published" in out
    total = sum(rf.size for rf in registry.dataset_files("lmo")) + registry.detection_file("lmo").size
    assert f"total: 4 file(s) to fetch, {fetch.human_bytes(total)}\n" in out + "\n"
    assert list(tmp_path.iterdir()) == []  # a dry run writes nothing


def test_dry_run_of_every_dataset_names_bop19_test_archives(tmp_path, capsys):
    assert fetch.main(["--datasets", *registry.DATASETS, "--detections", "--dry-run", "--root", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    for name in ("tless_test_primesense_bop19.zip", "hb_test_primesense_bop19.zip", "itodd_test_bop19.zip",
                 "ycbv_test_bop19.zip", "tudl_test_bop19.zip", "icbin_test_bop19.zip"):
        assert f"resolve/main/{name}" in out
    assert "28 file(s) to fetch" in out and "unknown size" in out


def test_every_registry_entry_is_complete():
    keys = [rf.key for rf in registry.all_files()]
    assert len(keys) == len(set(keys)) == 7 * 4 + 10
    for rf in registry.all_files():
        assert rf.licence and rf.what and rf.provenance and rf.dest
        assert all(u.startswith("https://") for u in rf.urls)
        assert rf.sha256 is None or re.fullmatch(r"[0-9a-f]{64}", rf.sha256)
        assert rf.urls or rf.gated


def test_weights_locations(tmp_path, monkeypatch):
    monkeypatch.setenv("GEO6D_WEIGHTS", str(tmp_path))
    assert registry.weights_path("dinov2_vitb14") == tmp_path / "dinov2_vitb14_pretrain.pth"
    assert registry.weights_file("dinov2_vitb14_reg").url.endswith("/dinov2_vitb14/dinov2_vitb14_reg4_pretrain.pth")
    assert registry.weights_path("dinov3_vits16") == tmp_path / "dinov3_vits16"
    monkeypatch.delenv("GEO6D_WEIGHTS")
    assert registry.weights_dir() == Path("~/.cache/geo6dpose/weights").expanduser()


def test_datasets_root_precedence(tmp_path, monkeypatch):
    monkeypatch.setenv("GEO6D_DATASETS", str(tmp_path / "env"))
    assert registry.datasets_root() == tmp_path / "env"
    assert registry.datasets_root(tmp_path / "arg") == tmp_path / "arg"
    monkeypatch.delenv("GEO6D_DATASETS")
    assert registry.datasets_root() == registry.REPO / "data" / "bop"


def test_gated_weights_fail_clearly_and_accept_a_local_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("GEO6D_WEIGHTS", str(tmp_path / "w"))
    assert fetch.main(["--weights", "dinov3_vitb16"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "gated" in err and "--weights-src" in err
    src = tmp_path / "hf"
    src.mkdir()
    (src / "config.json").write_text("{}")
    (src / "model.safetensors").write_bytes(b"weights")
    assert fetch.main(["--weights", "dinov3_vitb16", "--weights-src", str(src)]) == 0
    assert (tmp_path / "w" / "dinov3_vitb16" / "model.safetensors").read_bytes() == b"weights"
    items = fetch.plan([], False, ["dinov3_vitb16"], tmp_path, tmp_path / "w")
    assert items[0].action == "cached"
    with pytest.raises(WeightsError, match="config.json"):
        fetch.install_local(registry.weights_file("dinov3_vits16"), tmp_path, tmp_path / "w")


@pytest.mark.parametrize("argv, msg", [
    (["--datasets", "nope"], "unknown dataset 'nope'"),
    (["--weights", "resnet50"], "unknown backbone weights 'resnet50'"),
    ([], "nothing to fetch"),
    (["--detections", "--weights", "dinov2_vits14"], "--detections"),
])
def test_cli_errors_are_one_line(argv, msg, capsys):
    assert fetch.main(argv + ["--dry-run"]) == 1
    err = capsys.readouterr().err
    assert msg in err and err.count("\n") == 1 and "Traceback" not in err


def test_errors_are_geo6d_errors():
    assert issubclass(DownloadError, Geo6DError) and issubclass(VerificationError, DownloadError)


# ---- T-LESS models marker and the test-only overrides of the rehearsal ----------------------------


def test_model_markers_follow_each_datasets_model_folder():
    markers = {d: registry.dataset_files(d)[1].marker for d in registry.DATASETS}
    assert markers["tless"] == "tless/models_cad/models_info.json"  # T-LESS ships no models/
    assert all(m == f"{d}/models/models_info.json" for d, m in markers.items() if d != "tless")
    assert [f.filename for f in registry.dataset_files("hb")][2] == "hb_test_primesense_bop19.zip"
    assert "with GT" not in registry.dataset_files("itodd")[2].what


def test_url_base_and_test_hashes_are_test_only_overrides(tmp_path, monkeypatch):
    monkeypatch.delenv(registry.URL_BASE_ENV, raising=False)
    monkeypatch.delenv(registry.TEST_HASHES_ENV, raising=False)
    real = registry.dataset_files("lmo")[0]
    assert real.urls[0] == "https://huggingface.co/datasets/bop-benchmark/lmo/resolve/main/lmo_base.zip"
    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"lmo_base.zip": {"size": 7, "sha256": "ab" * 32}}))
    monkeypatch.setenv(registry.URL_BASE_ENV, "http://127.0.0.1:9/")
    monkeypatch.setenv(registry.TEST_HASHES_ENV, str(manifest))
    base, models = registry.dataset_files("lmo")[:2]
    assert base.urls[0] == "http://127.0.0.1:9/huggingface.co/datasets/bop-benchmark/lmo/resolve/main/lmo_base.zip"
    assert base.urls[1] == "http://127.0.0.1:9/bop.felk.cvut.cz/media/data/bop_datasets/lmo_base.zip"
    assert (base.size, base.sha256) == (7, "ab" * 32) and "test manifest" in base.provenance
    assert models.sha256 is None and "test manifest" not in models.provenance  # not in the manifest
    w = registry.weights_file("dinov2_vitb14")
    assert w.urls == ("http://127.0.0.1:9/dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth",)
    manifest.write_text("{not json")
    with pytest.raises(Geo6DError, match=registry.TEST_HASHES_ENV):
        registry.dataset_files("lmo")
