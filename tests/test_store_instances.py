"""Instance leases: episodes an instance left behind are failed by another instance sharing the
database, whatever host either runs on (runs on SQLite and on PostgreSQL)."""

from __future__ import annotations

from datetime import timedelta

from hybrid_agent.store import EpisodeRepository, EpisodeRow, InstanceRepository, Store
from hybrid_agent.store.episodes import new_owner
from hybrid_agent.store.rows import utcnow

LEASE_S = 30.0


def _episode(repo: EpisodeRepository, owner: str, *, running: bool = False) -> EpisodeRow:
    row = repo.create(
        owner=owner, env_id="CartPole-v1", planner="rules", planner_mode="sync", every_n=10
    )
    if running:
        repo.mark_running(row.id)
    return row


def _status(repo: EpisodeRepository, row: EpisodeRow) -> str:
    stored = repo.get(row.id)
    assert stored is not None
    return stored.status


def test_episodes_of_an_instance_whose_lease_ran_out_are_failed_by_another(store: Store) -> None:
    repo, instances = EpisodeRepository(store), InstanceRepository(store)
    now = utcnow()
    # Other hosts (say, containers whose host name changes on every restart): no process-id
    # check can tell whether these are alive; only their leases can.
    lost, alive = "container-1a2b:7:0a0a0a0a", "container-3c4d:7:0b0b0b0b"
    instances.beat(lost, now=now - timedelta(seconds=2 * LEASE_S))
    instances.beat(alive, now=now)
    sibling = new_owner()  # another app in this very process, serving beside us
    instances.beat(sibling)
    mine = new_owner()
    instances.beat(mine)

    lost_running = _episode(repo, lost, running=True)
    lost_queued = _episode(repo, lost)
    never_leased = _episode(repo, "old-host:1:0c0c0c0c", running=True)
    kept = [_episode(repo, alive, running=True), _episode(repo, sibling), _episode(repo, mine)]

    assert repo.fail_abandoned(owner=mine, lease_s=LEASE_S) == 3
    for row in (lost_running, lost_queued, never_leased):
        stored = repo.get(row.id)
        assert stored is not None and stored.status == "failed"
        assert stored.error is not None and "interrupted" in stored.error
    assert [_status(repo, r) for r in kept] == ["running", "queued", "queued"]
    assert repo.fail_abandoned(owner=mine, lease_s=LEASE_S) == 0  # nothing twice

    # A lease that is renewed keeps its episodes; one that ends (a clean shutdown, or no
    # renewal within the lease) gives them up.
    instances.beat(alive)
    assert repo.fail_abandoned(owner=mine, lease_s=LEASE_S) == 0
    instances.leave(alive)
    assert repo.fail_abandoned(owner=mine, lease_s=LEASE_S) == 1
    assert _status(repo, kept[0]) == "failed"
    assert [_status(repo, r) for r in kept[1:]] == ["queued", "queued"]


def test_without_leases_only_this_host_can_be_judged(store: Store) -> None:
    repo = EpisodeRepository(store)
    elsewhere = _episode(repo, "another-host:1:abcd1234")
    earlier_app = _episode(repo, new_owner())  # this process, not the current app: gone
    assert repo.fail_abandoned(owner=new_owner()) == 1
    assert _status(repo, elsewhere) == "queued" and _status(repo, earlier_app) == "failed"


def test_expired_instances_are_forgotten_after_ten_leases(store: Store) -> None:
    instances = InstanceRepository(store)
    now = utcnow()
    instances.beat("old:1:00000001", now=now - timedelta(seconds=11 * LEASE_S))
    instances.beat("recent:1:00000002", now=now - timedelta(seconds=2 * LEASE_S))
    assert instances.forget_expired(lease_s=LEASE_S, now=now) == 1
    assert instances.alive(lease_s=3 * LEASE_S, now=now) == {"recent:1:00000002"}
