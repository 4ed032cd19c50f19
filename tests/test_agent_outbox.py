"""The on-disk outbox: keyframes wait on disk while the server is away and are all delivered
once it appears (none lost, duplicates only as resends); acks delete them; a full outbox
blocks instead of dropping; restarts keep seqs unique and continue the odometry."""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np
import pytest

import protocol
from agents.outbox import KeyframeRecord, Outbox, OutboxClosed, OutboxConfig, OutboxError, _npy_bytes
from conftest import agent_free_endpoint, agent_wait_for


def _record(seq: int) -> KeyframeRecord:
    return KeyframeRecord(seq, 10 * seq, 0.1 * seq, np.eye(4))


def _add(outbox: Outbox, seq: int, **kw) -> None:
    outbox.add(seq, b"kf%d" % seq, np.zeros((5, 3), np.float32), _record(seq), **kw)


@pytest.mark.timeout(120)
def test_keyframes_made_while_the_server_is_absent_are_all_delivered_when_it_appears(agent_config, agent_harness):
    endpoint = agent_free_endpoint()
    running = agent_harness.start_agent(agent_config(endpoint))   # nobody listens there yet
    outbox = running.agent.outbox
    agent_wait_for(lambda: running.agent.service.state == "draining", 60, "the source to be processed")
    assert outbox.pending() == list(range(8))                  # all on disk, none sent anywhere
    assert len(list((outbox.root / "pending").glob("*.kf"))) == 8
    server = agent_harness.start_server(endpoint)
    agent_wait_for(lambda: not outbox.pending(), 20, "every keyframe acknowledged")
    seqs = server.seqs("robot0")
    assert sorted(set(seqs)) == list(range(8))                 # none lost
    # duplicates can only be resends of the same keyframe, byte for byte
    by_seq: dict[int, set[bytes]] = {}
    for key, data in server.samples:
        by_seq.setdefault(protocol.parse_key(key).seq, set()).add(data)
    assert all(len(v) == 1 for v in by_seq.values())
    agent_wait_for(lambda: running.agent.service.state == "idle", 5, "idle")
    assert list((outbox.root / "pending").glob("*.kf")) == []
    assert len(list((outbox.root / "scans").glob("*.npy"))) == 8   # dense scans stay for queries
    assert isinstance(server.get_scan("robot0", 7), protocol.ScanReply)


@pytest.mark.timeout(120)
def test_unacknowledged_keyframes_are_resent_until_acked_and_survive_a_server_restart(agent_config, agent_harness):
    endpoint = agent_free_endpoint()
    silent = agent_harness.start_server(endpoint, ack=False)   # receives but never acks (e.g. dies before logging)
    running = agent_harness.start_agent(agent_config(endpoint))
    outbox = running.agent.outbox
    agent_wait_for(lambda: running.agent.service.state == "draining", 60, "the source to be processed")
    agent_wait_for(lambda: min(Counter(silent.seqs("robot0")).get(s, 0) for s in range(8)) >= 2, 20,
                   "a resend of every keyframe")
    assert outbox.pending() == list(range(8))                  # nothing deleted without an ack
    assert running.agent.service.schedule.resends() >= 8
    silent.close()                                             # the server goes away ...
    time.sleep(0.5)
    server = agent_harness.start_server(endpoint)              # ... and a new one comes up on the same endpoint
    agent_wait_for(lambda: not outbox.pending(), 20, "every keyframe acknowledged by the new server")
    assert sorted(set(server.seqs("robot0"))) == list(range(8))


@pytest.mark.timeout(120)
def test_agent_restart_resumes_with_unique_seqs_and_continuous_odometry(agent_config, agent_harness, small_fleet):
    root, _, _ = small_fleet
    endpoint = agent_free_endpoint()
    first = agent_harness.start_agent(agent_config(endpoint, frames=(None, 4)))
    agent_wait_for(lambda: first.agent.service.state == "draining", 60, "frames 0-3")
    first.stop()                                                # stopped with 4 keyframes unacknowledged
    # restarted on the same outbox, now for the whole source
    second = agent_harness.start_agent(agent_config(endpoint))
    assert second.agent.start_frame == 4
    server = agent_harness.start_server(endpoint)
    agent_wait_for(lambda: second.agent.service.state == "idle", 60, "all keyframes acknowledged")
    kfs = {kf.seq: kf for kf in server.keyframes()}
    assert sorted(kfs) == list(range(8))                        # seqs continue, no repeats, no gaps
    assert [kfs[s].frame_index for s in range(8)] == list(range(8))  # no frame made a keyframe twice
    second.stop()
    # a run with another source on this outbox is refused: its odometry frame would not continue
    from agents.agent import Agent

    with pytest.raises(OutboxError, match="fresh --outbox"):
        Agent(agent_config(endpoint, source=f"kitti:{root / 'robot1'}", odometry_file=root / "robot1" / "poses.txt"))


@pytest.mark.timeout(180)
def test_kiss_icp_resume_reanchors_at_the_last_keyframe(agent_config, agent_harness):
    """After a restart KISS-ICP restarts at the last keyframe's scan, anchored at its stored
    pose, so the odometry frame does not jump between the two runs."""
    endpoint = agent_free_endpoint()
    first = agent_harness.start_agent(agent_config(endpoint, odometry_file=None, frames=(None, 5)))
    agent_wait_for(lambda: first.agent.service.state == "draining", 60, "frames 0-4")
    first.stop()
    second = agent_harness.start_agent(agent_config(endpoint, odometry_file=None))
    assert (second.agent.start_frame, second.agent.refeed) == (4, 4)
    agent_wait_for(lambda: second.agent.service.state == "draining", 60, "frames 5-7")
    second.stop()
    records = second.agent.outbox.records()
    assert [r.seq for r in records] == list(range(8))
    steps = [np.linalg.norm((np.linalg.inv(a.odom_pose) @ b.odom_pose)[:3, 3]) for a, b in zip(records, records[1:])]
    assert max(steps) < 0.3                                     # ~2-8 cm per frame: no jump at the restart


@pytest.mark.timeout(120)
def test_a_full_outbox_blocks_the_agent_until_the_server_acks(agent_config, agent_harness):
    endpoint = agent_free_endpoint()
    running = agent_harness.start_agent(agent_config(endpoint, outbox_limits=OutboxConfig(max_pending=3, fsync=False)))
    agent_wait_for(lambda: running.agent.service.state == "blocked", 60, "the agent to block on a full outbox")
    time.sleep(0.5)
    assert running.agent.outbox.pending() == [0, 1, 2]            # it waits; nothing was dropped
    server = agent_harness.start_server(endpoint)
    agent_wait_for(lambda: running.agent.service.state == "idle", 60, "every keyframe acknowledged")
    assert sorted(set(server.seqs("robot0"))) == list(range(8))


def test_a_full_outbox_blocks_the_producer_until_an_ack_frees_space(tmp_path):
    outbox = Outbox(tmp_path / "ob", "f1", "r1", OutboxConfig(max_pending=2, fsync=False))
    _add(outbox, 0)
    _add(outbox, 1)
    assert outbox.is_full()
    blocked = []
    done = threading.Event()
    producer = threading.Thread(target=lambda: (_add(outbox, 2, on_blocked=blocked.append), done.set()))
    producer.start()
    time.sleep(0.5)
    assert not done.is_set() and blocked == [True]              # waiting, nothing dropped
    assert outbox.ack(0) == "acked"
    producer.join(5)
    assert done.is_set() and blocked == [True, False]
    assert outbox.pending() == [1, 2]
    assert outbox.ack(0) == "duplicate" and outbox.ack(99) == "unknown"
    # a stop request ends the wait with OutboxClosed, and the seq is not consumed
    with pytest.raises(OutboxClosed):
        _add(outbox, 3, stopping=lambda: True)
    assert outbox.next_seq == 3


def test_outbox_reopens_after_a_crash_without_losing_or_repeating_seqs(tmp_path):
    folder = tmp_path / "ob"
    outbox = Outbox(folder, "f1", "r1", OutboxConfig(fsync=False))
    for seq in range(3):
        _add(outbox, seq)
    outbox.ack(0)
    # a crash mid-way through keyframe 3: its scan was written, its keyframe not; the log
    # ends in half a line
    (folder / "scans" / f"{3:012d}.npy").write_bytes(b"partial")
    with open(folder / "keyframes.log", "a") as f:
        f.write("3 30 0.3 1.0 0")
    reopened = Outbox(folder, "f1", "r1", OutboxConfig(fsync=False))
    assert reopened.next_seq == 3 and reopened.pending() == [1, 2]
    assert not (folder / "scans" / f"{3:012d}.npy").exists()   # orphan removed
    assert [r.seq for r in reopened.records()] == [0, 1, 2]
    assert reopened.read_keyframe(2) == b"kf2" and reopened.read_keyframe(0) is None
    assert reopened.read_scan(0)[0].shape == (5, 3)            # acked keyframes keep their scans
    with pytest.raises(OutboxError, match="belongs to robot 'r1'"):
        Outbox(folder, "f1", "r2")


def test_dense_scans_of_acked_keyframes_are_pruned_oldest_first_within_the_budget(tmp_path):
    scan_bytes = len(_npy_bytes(np.zeros((5, 3), np.float32)))
    outbox = Outbox(tmp_path / "ob", "f1", "r1", OutboxConfig(max_scan_bytes=3 * scan_bytes, fsync=False))
    for seq in range(5):
        _add(outbox, seq)
    assert outbox.stats()["scans"] == 5           # pending scans are never pruned
    for seq in range(5):
        outbox.ack(seq)
    assert outbox.stats()["scans"] == 3
    assert outbox.read_scan(0)[0] is None and "pruned" in outbox.read_scan(0)[1]
    assert outbox.read_scan(4)[0] is not None


@pytest.mark.timeout(120)
def test_client_mode_agent_waits_for_its_router_then_delivers_through_it(agent_config, agent_harness):
    """In client mode zenoh.open fails while the router is down: the agent keeps making
    keyframes into its outbox and retries, then delivers through the router."""
    from agents.zenoh_session import ZenohConfig

    endpoint = agent_free_endpoint()
    running = agent_harness.start_agent(agent_config(endpoint, zenoh=ZenohConfig(connect=(endpoint,), mode="client")))
    agent_wait_for(lambda: running.agent.service.state == "draining", 60, "the source to be processed")
    assert running.agent.service.counts["open_failures"] >= 1 and not running.agent.service.connected.is_set()
    agent_harness.start_router(endpoint)
    server = agent_harness.start_server(endpoint, via_router=True)
    agent_wait_for(lambda: running.agent.service.state == "idle", 30, "delivery through the router")
    assert sorted(set(server.seqs("robot0"))) == list(range(8))
    assert isinstance(server.get_scan("robot0", 5), protocol.ScanReply)
    assert "robot0" in server.alive
