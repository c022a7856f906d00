"""The job store alone: event sequences, terminal states, idempotency and the in-memory tail."""

from __future__ import annotations

import threading

import pytest

from service.store import BakeStatus, ConcurrencyLimit, IdempotencyConflict, Store


@pytest.fixture
def store(tmp_path):
    return Store(tmp_path / "store.sqlite3")


def new_bake(store, bake_id="b1", tenant="t", key=None, request_hash="h", max_active=10):
    return store.create_bake(bake_id, tenant, "sha256:s", "sha256:l", {"rays_per_probe": 1}, key, request_hash,
                             max_active)


def test_each_bake_numbers_its_events_densely_from_one(store):
    new_bake(store, "a")
    new_bake(store, "b")
    for i in range(5):
        store.record_progress("a", "irradiance", i, 5)
        store.record_progress("b", "depth", i, 5)
    store.set_status("a", BakeStatus.RUNNING)
    for bake in ("a", "b"):
        events = store.events_after(bake, 0)
        assert [e.seq for e in events] == list(range(1, len(events) + 1))
        assert all(e.data["bake_id"] == bake and e.data["seq"] == e.seq for e in events)
    all_events = store.tenant_events_after("t", 0)
    assert [e.pos for e in all_events] == sorted({e.pos for e in all_events})
    assert len(all_events) == 1 + 5 + 1 + 1 + 5


def test_terminal_states_never_change(store):
    new_bake(store)
    assert store.set_status("b1", BakeStatus.RUNNING).status is BakeStatus.RUNNING
    assert store.set_status("b1", BakeStatus.SUCCEEDED, volume_sha256="v").status is BakeStatus.SUCCEEDED
    before = store.events_after("b1", 0)
    for status in BakeStatus:
        assert store.set_status("b1", status, error="late") is None
    store.record_progress("b1", "depth", 1, 1)
    bake = store.bake("b1")
    assert bake.status is BakeStatus.SUCCEEDED and bake.error is None and bake.volume_sha256 == "v"
    assert store.events_after("b1", 0) == before
    assert before[-1].kind == "done"


def test_a_cancelling_bake_does_not_go_back_to_running(store):
    new_bake(store)
    store.set_status("b1", BakeStatus.CANCELLING)
    assert store.set_status("b1", BakeStatus.RUNNING) is None
    assert store.set_status("b1", BakeStatus.CANCELLED).status is BakeStatus.CANCELLED


def test_idempotency_key_reuse_and_the_concurrency_limit(store):
    first, created = new_bake(store, "b1", key="k", request_hash="h1", max_active=2)
    again, created_again = new_bake(store, "b2", key="k", request_hash="h1", max_active=2)
    assert created and not created_again and again.id == first.id
    with pytest.raises(IdempotencyConflict):
        new_bake(store, "b3", key="k", request_hash="h2", max_active=2)
    new_bake(store, "b4", max_active=2)
    with pytest.raises(ConcurrencyLimit):
        new_bake(store, "b5", max_active=2)
    new_bake(store, "b6", tenant="other", max_active=2)  # the limit is per tenant
    store.set_status("b1", BakeStatus.FAILED, error="x")
    new_bake(store, "b7", max_active=2)  # a finished bake frees its slot


def test_reads_from_the_in_memory_tail_equal_reads_from_sqlite(tmp_path):
    path = tmp_path / "store.sqlite3"
    writer = Store(path)
    for b in range(3):
        new_bake(writer, f"b{b}")
    threads = [threading.Thread(target=lambda b=b: [writer.record_progress(f"b{b}", "irradiance", i, 50)
                                                    for i in range(50)]) for b in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    reader = Store(path)  # a fresh process's view: nothing in memory, everything from SQLite
    for cursor in (0, 1, 17, 100, 152, 153, 1000):
        assert writer.tenant_events_after("t", cursor) == reader.tenant_events_after("t", cursor)
    for bake in ("b0", "b1", "b2"):
        full = reader.events_after(bake, 0)
        for k in range(len(full)):
            assert writer.events_after(bake, full[k].seq, pos=full[k].pos) == full[k + 1:]


def test_events_survive_reopening_the_store_and_numbering_continues(tmp_path):
    path = tmp_path / "store.sqlite3"
    first = Store(path)
    new_bake(first)
    first.record_progress("b1", "prepare", 1, 1)
    first.close()
    second = Store(path)
    second.record_progress("b1", "irradiance", 1, 4)
    assert [e.seq for e in second.events_after("b1", 0)] == [1, 2, 3]
    assert second.unfinished_bakes()[0].id == "b1"
