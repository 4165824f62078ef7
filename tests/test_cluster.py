"""Extrapolations and library builds on a Dask cluster (btf_core.cluster): a real LocalCluster of two
worker processes over TCP. The outputs must be the bytes of the in-process run; a worker killed with
SIGKILL mid-build is survived; a cancel leaves nothing behind."""
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from btf_core import cluster, workflow
from btf_core.errors import BTFCancelled, BTFValueError
from btf_core.publish import is_temporary

import distributed  # noqa: E402  (a dependency of the test command: requirements.lock)

pytestmark = pytest.mark.filterwarnings("ignore:Port .* is already in use")  # the dashboard port, unused
QUICK_FIT = "[material.fit]\npairs = 96\nholdout = 48\niterations = 4\n"
#: record fields that say when and how long, or where the staging folder was: not the result
VOLATILE = {"timing_s", "seconds", "core_seconds", "built", "written", "mtime_ns", "build_s", "write_s", "search_s",
            "per_texel_ms", "output_bytes", "file", "time_s"}


@pytest.fixture(scope="module")
def local_cluster():
    c = distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None)
    yield c
    c.close()


@pytest.fixture(scope="module")
def big_scans(capture, tmp_path_factory):
    """A 512 x 512 texel scan set: the capture's prepared scans mirrored out to that size."""
    from btf_core.prepare.pipeline import ScanSet, read_scanset, write_scanset
    ss = read_scanset(capture / "prepared")
    h, w = ss.shape
    reps = (-(-512 // h), -(-512 // w))
    images = []
    for im in ss.images:
        tile = np.concatenate([im, im[::-1]], axis=0)
        tile = np.concatenate([tile, tile[:, ::-1]], axis=1)
        images.append(np.ascontiguousarray(np.tile(tile, (reps[0], reps[1], 1))[:512, :512]))
    rec = dict(ss.record, size_texels=[512, 512])
    out = tmp_path_factory.mktemp("big") / "scans"
    write_scanset(ScanSet(images, ss.lamp_azimuths_deg, ss.lamp_angle_deg, ss.pitch_mm, rec), out)
    return out


def _stable(value):
    """A record without its volatile fields (times, paths of staging folders; in an output set's
    manifest, the sizes and hashes of its JSON records, which hold those)."""
    if isinstance(value, dict):
        if value.get("format") == "btf-output-set":
            value = {**value, "files": {k: (None if k.endswith(".json") else v) for k, v in value["files"].items()}}
        return {k: _stable(v) for k, v in value.items() if k not in VOLATILE}
    if isinstance(value, list):
        return [_stable(v) for v in value]
    return value


def assert_same_tree(a: Path, b: Path):
    """Every file of ``a`` is in ``b`` with the same bytes (JSON: the same stable content), and back."""
    files_a = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(b) for p in b.rglob("*") if p.is_file())
    assert files_a == files_b
    assert files_a
    for rel in files_a:
        if rel.suffix == ".json":
            assert _stable(json.loads((a / rel).read_text())) == _stable(json.loads((b / rel).read_text())), rel
        else:
            assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel


@pytest.mark.parametrize("blend", [None, 3])
def test_extrapolation_on_a_cluster_is_the_in_process_one(capture, big_scans, local_cluster, tmp_path, blend):
    btf = capture / "sample.btf"
    p = {"R": 1, "blend": blend}
    here = workflow.extrapolate(btf, big_scans, tmp_path / "here" / "full.btf", p, band_texels=16384)
    there = workflow.extrapolate(btf, big_scans, tmp_path / "there" / "full.btf", p, band_texels=16384,
                                 scheduler=local_cluster.scheduler_address)
    assert here.data["record"]["target"]["size_texels"] == [512, 512]
    assert_same_tree(tmp_path / "here", tmp_path / "there")
    assert set(there.outputs) == set(here.outputs)


def test_auto_with_the_appearance_term_on_a_cluster_is_the_in_process_one(capture, local_cluster, tmp_path):
    """The learned model travels with the search's index to the workers."""
    btf, scans = capture / "sample.btf", capture / "prepared"
    p = {"appearance_weight": 0.5, "blend": 2}
    here = workflow.extrapolate(btf, scans, tmp_path / "here" / "full.btf", p, auto=True, band_texels=4096)
    workflow.extrapolate(btf, scans, tmp_path / "there" / "full.btf", p, auto=True, band_texels=4096,
                         scheduler=local_cluster.scheduler_address)
    assert here.data["record"]["appearance"]["weight"] == 0.5
    assert_same_tree(tmp_path / "here", tmp_path / "there")


def _kill_a_busy_worker(client, key_part: str, delay_s: float) -> str:
    """SIGKILL the first worker seen running a task whose key holds ``key_part``; returns its address."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < 60:
        busy = [w for w, keys in client.processing().items() if any(key_part in str(k) for k in keys)]
        if busy:
            time.sleep(delay_s)  # into the task
            pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
            os.kill(pid, signal.SIGKILL)
            return busy[0]
        time.sleep(0.02)
    raise AssertionError(f"no {key_part} task started")


def test_a_worker_killed_mid_band_is_survived(capture, big_scans, tmp_path):
    btf = capture / "sample.btf"
    here = workflow.extrapolate(btf, big_scans, tmp_path / "here" / "full.btf", {"R": 1}, band_texels=4096)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc, \
            distributed.Client(lc) as client:
        out = {}
        run = threading.Thread(target=lambda: out.update(r=workflow.extrapolate(
            btf, big_scans, tmp_path / "there" / "full.btf", {"R": 1}, band_texels=4096,
            scheduler=lc.scheduler_address)))
        run.start()
        _kill_a_busy_worker(client, "_band_from_folder", 0.05)
        run.join(timeout=300)
        assert not run.is_alive()
    assert out["r"].outputs.keys() == here.outputs.keys()
    assert_same_tree(tmp_path / "here", tmp_path / "there")


def test_a_cancelled_extrapolation_on_a_cluster_writes_nothing(capture, big_scans, local_cluster, tmp_path):
    seen = []

    def cancel():
        # in the search pass (past 2/3 of the search's 0.8 share of 1000), after some bands came back
        return bool(seen) and seen[-1] > 600

    with pytest.raises(BTFCancelled):
        workflow.extrapolate(capture / "sample.btf", big_scans, tmp_path / "out" / "full.btf", {"R": 1},
                             band_texels=4096, scheduler=local_cluster.scheduler_address, cancel=cancel,
                             progress=lambda done, total: seen.append(done))
    assert not (tmp_path / "out").exists() or not any((tmp_path / "out").iterdir())
    with distributed.Client(local_cluster) as client:
        time.sleep(0.5)
        assert not any(client.processing().values())  # no band left running


def test_cli_extrapolates_on_a_local_cluster_of_its_own(capture, tmp_path, monkeypatch):
    from btf_core.cli import main
    for name in ("MALLOC_TRIM_THRESHOLD_", "OMP_NUM_THREADS"):  # set by the other tests' clusters' Nannies
        monkeypatch.delenv(name, raising=False)
    args = ["extrapolate", "--btf", str(capture / "sample.btf"), "--scans", str(capture / "prepared"), "-R", "0"]
    assert main(args + ["-o", str(tmp_path / "here" / "full.btf")]) == 0
    assert main(args + ["-o", str(tmp_path / "there" / "full.btf"), "--workers", "2"]) == 0
    assert_same_tree(tmp_path / "here", tmp_path / "there")
    # the Nannies' settings do not stay in this process (a later Blender subprocess inherits them)
    assert "MALLOC_TRIM_THRESHOLD_" not in os.environ and "OMP_NUM_THREADS" not in os.environ


def _catalog(folder: Path, capture: Path, names=("Leather A", "Leather B", "Leather C"), broken: bool = True) -> Path:
    extra = {"Leather A": "R = 0", "Leather B": "R = 1", "Leather C": "R = 1\nws = 2.0"}
    text = ""
    for n in names:
        text += (f'[[material]]\nname = "{n}"\ncategory = "Leather"\nbtf = "{capture / "sample.btf"}"\n'
                 f'scanset = "{capture / "prepared"}"\n[material.extrapolate]\n{extra[n]}\n{QUICK_FIT}\n')
    if broken:
        (folder / "broken.btf").write_bytes(b"not a btf at all")
        text += '[[material]]\nname = "Broken"\nextrapolated = "broken.btf"\n'
    p = folder / "CATALOG.toml"
    p.write_text(text)
    return p


@pytest.fixture(scope="module")
def in_process_library(capture, tmp_path_factory):
    d = tmp_path_factory.mktemp("library")
    cat = _catalog(d, capture)
    report = workflow.library_build(cat, d / "lib")
    return cat, d / "lib", report


def _materials(lib: Path):
    return [p for p in sorted(lib.iterdir()) if p.is_dir()]


def test_library_on_a_cluster_is_the_in_process_one(in_process_library, local_cluster, tmp_path):
    cat, here, r_here = in_process_library
    seen = []
    r = workflow.library_build(cat, tmp_path / "lib", scheduler=local_cluster.scheduler_address,
                               progress=lambda done, total, name: seen.append((done, total, name)))
    # rows in the catalog's order, whatever order the cluster finished them in
    assert [(row.name, row.status) for row in r.rows] == [(row.name, row.status) for row in r_here.rows]
    assert {row.name: row.status for row in r.rows} == {"Leather A": "built", "Leather B": "built",
                                                        "Leather C": "built", "Broken": "failed"}
    assert "broken.btf" in r.row("Broken").note  # the bad input fails that material only, as in process
    assert sorted(r.pending) == sorted(r_here.pending)
    assert [d for d, _, _ in seen[:4]] == [0, 1, 2, 3] and all(t == 4 for _, t, _ in seen)
    assert all(name.endswith("on the cluster") for _, _, name in seen[:4])
    for folder in _materials(here):
        assert_same_tree(folder, tmp_path / "lib" / folder.name)
    m_here = json.loads((here / "library.json").read_text())
    m_there = json.loads((tmp_path / "lib" / "library.json").read_text())
    assert _stable(m_here) == _stable(m_there)


def test_a_worker_killed_mid_build_is_survived(in_process_library, capture, tmp_path):
    _, here, _ = in_process_library
    cat = _catalog(tmp_path, capture, names=("Leather B", "Leather C"), broken=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as lc, \
            distributed.Client(lc) as client:
        out = {}
        build = threading.Thread(target=lambda: out.update(
            report=workflow.library_build(cat, tmp_path / "lib", scheduler=lc.scheduler_address)))
        build.start()
        _kill_a_busy_worker(client, "_material_task", 0.5)  # into the material: its staging folder is written
        build.join(timeout=300)
        assert not build.is_alive()
    r = out["report"]
    assert {row.name: row.status for row in r.rows} == {"Leather B": "built", "Leather C": "built"}
    for slug in ("leather-b", "leather-c"):
        assert_same_tree(here / slug, tmp_path / "lib" / slug)  # nothing written twice or half
    left = [p for p in (tmp_path / "lib").rglob("*") if is_temporary(p.name)]
    assert left == []


def test_cancel_stops_the_build_and_leaves_nothing_behind(capture, local_cluster, tmp_path):
    cat = _catalog(tmp_path, capture, broken=False)
    client = distributed.Client(local_cluster)
    started = []

    def cancel():
        if not started:
            started.extend(k for keys in client.processing().values() for k in keys if "_material_task" in str(k))
            return False
        return True

    try:
        with pytest.raises(BTFCancelled):
            workflow.library_build(cat, tmp_path / "lib", scheduler=local_cluster.scheduler_address, cancel=cancel)
        time.sleep(0.5)
        assert not client.processing() or not any(client.processing().values())  # the graph is stopped
    finally:
        client.close()
    left = [p for p in (tmp_path / "lib").rglob("*") if p.is_file() or is_temporary(p.name)]
    assert left == []


def test_paths_the_workers_cannot_see_and_option_errors_are_clear(local_cluster, tmp_path, monkeypatch):
    with distributed.Client(local_cluster) as client:
        cluster.check_visible(client, [tmp_path])
        with pytest.raises(BTFValueError, match="not visible to the cluster's worker .*shared file system"):
            cluster.check_visible(client, [tmp_path / "elsewhere"])
    with pytest.raises(BTFValueError, match="expected one of them"):
        with cluster.session("tcp://127.0.0.1:1", 2):
            pass
    with pytest.raises(BTFValueError, match="at least 1 worker"):
        with cluster.session(None, 0):
            pass
    monkeypatch.setattr(cluster, "CONNECT_TIMEOUT", "1s")
    with pytest.raises(BTFValueError, match="tcp://127.0.0.1:9: no Dask scheduler answered"):
        with cluster.session("tcp://127.0.0.1:9"):
            pass
