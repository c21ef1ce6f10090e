"""`hcrl soak` (hcrl_ros/ros/soak.py): its rosbags check on a written bag (fast), and the short soak itself,
every node kind killed and restarted once (slow)."""
from __future__ import annotations

import json
import sys
import uuid

import pytest

from rclpy.serialization import serialize_message

from hcrl_ros.ros.soak import check_bags
from test_bag import Rec, synthetic_episodes, write_bag

SECOND = 1_000_000_000


def _copy(rec: Rec, later: int, **changes) -> Rec:
    """The same message received again `later` ns afterwards, its content changed by `changes`."""
    msg = type(rec.msg)()
    for field in rec.msg.get_fields_and_field_types():
        setattr(msg, field, getattr(rec.msg, field))
    for field, value in changes.items():
        setattr(msg, field, value)
    return rec._replace(msg=msg, log_time=rec.log_time + later, data=serialize_message(msg))


def test_check_tells_resends_from_duplicates_and_puts_broken_episodes_down_to_kills_or_lost(tmp_path):
    messages = synthetic_episodes(episodes=5, steps=4)

    def find(topic, episode, step=None):
        return next(i for i, r in enumerate(messages) if r.topic.endswith("/" + topic) and r.msg.episode == episode
                    and (step is None or r.msg.step == step))

    # episode 1: the env re-sent step 2 half a second on, the controllers answered it again (identical)
    resend = [_copy(messages[find(t, 1, 2)], SECOND // 2) for t in ("observation", "termination", "subtask",
                                                                     "action")]
    # episode 2: an action of other content for a step already answered, and one receipt written twice
    conflicting = _copy(messages[find("action", 2, 1)], SECOND, action=7)
    twice = _copy(messages[find("termination", 2, 3)], 0)
    # episode 3: an action lost; episode 4: its summary disagrees with the observations
    del messages[find("action", 3, 2)]
    messages[find("episode_summary", 4)] = _copy(messages[find("episode_summary", 4)], 0, steps=3)
    bag = write_bag(tmp_path / "bag", messages + resend + [conflicting, twice])

    spans = {e: (10.0 * e, 10.0 * e + 9) for e in range(5)}
    figures = check_bags([bag], 5, spans, windows=[])
    assert (figures["complete"], figures["resent"], figures["duplicated"]) == (3, 4, 2)
    assert figures["lost_episodes"] == [3, 4] and figures["steps"] == 3 * 4
    assert "action missing at steps [2]" in figures["problems"]["3"]
    assert any(p.startswith("summary steps 3") for p in figures["problems"]["4"])
    assert figures["messages_by_topic"]["observation"] == 5 * 5 + 1

    # a kill whose window meets episode 3's span takes it; one that meets no span takes nothing
    windows = [{"node": "recorder", "start": 31.0, "end": 32.0}, {"node": "env", "start": 59.5, "end": 59.9}]
    figures = check_bags([bag], 5, spans, windows)
    assert figures["hit_by_kills"] == {"killed: recorder": 1} and figures["lost_episodes"] == [4]

    # an episode that is nowhere in the bags is lost too; a recorder's second bag with the latched summaries
    # of the first is not a duplicate
    later = tmp_path / "later"
    summaries = [_copy(r, 100 * SECOND) for r in messages if r.topic.endswith("/episode_summary")]
    write_bag(later, summaries)
    figures = check_bags([bag, later], 6, spans, windows=[])
    assert figures["lost_episodes"] == [3, 4, 5] and figures["latched_copies"] == 5
    assert figures["duplicated"] == 2


@pytest.mark.slow
def test_soak_with_every_node_kind_killed_once_loses_nothing_outside_the_kills(process, tmp_path):
    """400 episodes, env / meta controller / subtask controller / recorder SIGKILLed and restarted at 10, 20,
    30 and 40 % or, where a restart took longer, once the last kill's window is over (the recorder early enough
    that its second bag records episodes): the restarted env is
    served, a controller's kill costs at most one episode, nothing is lost or duplicated."""
    ns = f"/soak_{uuid.uuid4().hex[:8]}"
    run = process([sys.executable, "-u", "-m", "hcrl_ros.cli", "soak", "--episodes", "400", "--kill-at", "0.1",
                   "0.2", "0.3", "0.4", "--namespace", ns, "--log-dir", str(tmp_path), "--json", "--timeout",
                   "240"], name="hcrl-soak")
    code = run.wait(300)
    result = json.loads(next(line for line in run.output().splitlines() if line.startswith("{")))
    assert code == 0, run.output()[-3000:]
    assert [k["node"] for k in result["kills"]] == ["env", "meta_controller", "subtask_controller", "recorder"]
    assert result["lost"] == 0 and result["duplicated"] == 0 and result["aborted_without_kill"] == 0
    assert result["served_after_env_restart"] > 0 and len(result["bags"]) == 2 and result["repaired"]
    hits = result["hit_by_kills"]
    assert hits.get("killed: env") == 1, hits
    # a killed controller costs at most its episode in flight: aborted by the env (no action within
    # action_timeout), or cut (its answers of the killed step missing), or none when the restarted one
    # answered the env's re-sent observation in time
    for node in ("meta_controller", "subtask_controller"):
        mine = {k: n for k, n in hits.items() if k.endswith(f"(kill of {node})") or k == f"killed: {node}"}
        assert sum(mine.values()) <= 1 and all("action_timeout" in k for k in mine if k.startswith("aborted")), \
            (hits, result["hit_problems"])
    # most episodes whole; the recorder's second bag has some of them
    assert result["complete"] >= 80 - 3 - hits.get("killed: recorder", 0) - 2 and result["complete"] > 40
    assert result["recorded_episodes"] > 80 * 0.4 + 10
    assert result["steps"] > 0 and result["messages"] > result["steps"] * 4
