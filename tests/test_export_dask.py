"""Export on a real Dask cluster (``export_corpus(scheduler=...)``): the corpus is the
same bytes as the local pool's, whatever order the chunks finish in; errors are one line."""

from __future__ import annotations

import socket
import sys
from pathlib import Path

import pytest

pytest.importorskip("dask.distributed")

from dask.distributed import Client, LocalCluster  # noqa: E402
from test_export_corpus import _tree  # noqa: E402

from emacap.cli.simulate import write_session  # noqa: E402
from emacap.errors import UsageError  # noqa: E402
from emacap.export import Corpus, ExportSettings, corpus, distributed, export_corpus  # noqa: E402
from emacap.simulators import SimConfig  # noqa: E402

TRIALS, SECONDS = 7, 2.0


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Path:
    s = tmp_path_factory.mktemp("dask") / "S01"
    write_session(s, SimConfig(seed=11), TRIALS, SECONDS)
    return s


@pytest.fixture(scope="module")
def cluster() -> LocalCluster:
    with LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                      dashboard_address=None, scheduler_port=0) as c:  # fmt: skip
        yield c


@pytest.fixture
def small_chunks(monkeypatch: pytest.MonkeyPatch) -> None:
    """Chunks of 2, so 7 utterances are 4 tasks spread over both workers."""
    monkeypatch.setattr(corpus, "CHUNK", 2)


def test_cluster_corpus_is_the_local_pools_bytes(session: Path, cluster: LocalCluster,
                                                 tmp_path: Path, small_chunks: None) -> None:  # fmt: skip
    local, remote = tmp_path / "local", tmp_path / "dask"
    settings = ExportSettings(group_by="trial", textgrid=True)
    export_corpus([session], local, settings, workers=2)
    seen: list[str] = []

    def bar(results, total):  # type: ignore[no-untyped-def]
        for r in results:
            seen.append(r["id"])
            yield r

    report = export_corpus([session], remote, settings, scheduler=cluster.scheduler_address,
                           progress=bar)  # fmt: skip
    assert report.exported == TRIALS and sorted(seen) == sorted(Corpus(local).ids())
    assert _tree(remote) == _tree(local)


def test_finishing_order_does_not_matter(session: Path, cluster: LocalCluster, tmp_path: Path,
                                         small_chunks: None) -> None:  # fmt: skip
    """Results handed on last-finished first (through the progress hook) and a client
    object instead of an address: the same bytes."""
    local, remote = tmp_path / "local", tmp_path / "dask"
    export_corpus([session], local, workers=1)

    def backwards(results, total):  # type: ignore[no-untyped-def]
        return reversed(list(results))

    with Client(cluster, set_as_default=False) as client:
        export_corpus([session], remote, scheduler=client, progress=backwards)
        assert client.status == "running"  # the caller's client stays open
    assert _tree(remote) == _tree(local)


def test_relative_paths_reach_workers_elsewhere(session: Path, cluster: LocalCluster,
                                                tmp_path: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    """The workers' working folder is not the client's: sources and ``out`` given
    relative to the client's still work, and the manifest names them as given."""
    monkeypatch.chdir(session.parent)
    export_corpus([session.name], tmp_path / "local", workers=1)
    export_corpus([session.name], "dask-rel", scheduler=cluster.scheduler_address)
    assert _tree(session.parent / "dask-rel") == _tree(tmp_path / "local")


def test_worker_usage_error_reaches_the_caller(session: Path, cluster: LocalCluster,
                                               tmp_path: Path) -> None:  # fmt: skip
    with pytest.raises(UsageError, match="landmarks: XY not in the layout"):
        export_corpus([session], tmp_path / "c", ExportSettings(landmarks=("TT", "XY")),
                      scheduler=cluster.scheduler_address)  # fmt: skip


def test_unreachable_scheduler_is_one_line(session: Path, tmp_path: Path,
                                           monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    monkeypatch.setattr(distributed, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    with pytest.raises(UsageError) as e:
        export_corpus([session], tmp_path / "c", scheduler=address)
    msg = str(e.value)
    assert msg.startswith(f"scheduler: cannot reach a Dask scheduler at {address} within 1 s")
    assert "\n" not in msg
    assert not (tmp_path / "c").exists()  # nothing made before the cluster answers


def test_unreachable_scheduler_leaves_a_corpus_as_it_was(
        session: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    out = tmp_path / "c"
    export_corpus([session], out, workers=1)
    before = {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()}
    monkeypatch.setattr(distributed, "CONNECT_TIMEOUT_S", 1.0)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        address = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    with pytest.raises(UsageError, match="cannot reach"):
        export_corpus([session], out, force=True, scheduler=address)
    assert {p.relative_to(out): p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def test_without_dask_the_extra_is_named(session: Path, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:  # fmt: skip
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # as if not installed
    with pytest.raises(UsageError, match=r"^scheduler: Dask is not installed.*emacap\[dask\]"):
        export_corpus([session], tmp_path / "c", scheduler="tcp://127.0.0.1:8786")
