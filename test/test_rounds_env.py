"""The env's round core (hcrl_ros/rounds/env.py) in-process: episodes numbered as they start, the actions a
round takes and the ones it counts, a step, a terminal observation and an aborted episode's summary. The node
around it (publishing, deadlines, goals) is checked over DDS in test_ros_protocol.py, test_ros_batch.py and
test_ros_action.py."""
from __future__ import annotations

from types import SimpleNamespace

from hcrl_ros.rounds.env import EnvRounds
from hcrl_ros.rounds.keys import Ignored
from hcrl_ros.rounds.spec import Rejected
from hcrl_ros.world.experts import ExpertAgent
from hcrl_ros.world.world import BatchedWorld, WorldConfig

RUN = "0123456789abcdef"


class Grid:
    """What the core asks of a world adapter (hcrl_ros/ros/worlds.py GridWorld), without its messages."""

    def map_size(self, world, row=0):
        return int(world.map_size[row])

    def terminal_state(self, world, info, row=0):
        return info.terminal_observation[row], (0, 0)


def make_core(batch: int = 1, episodes: int = 0, first: int = 7):
    world = BatchedWorld(batch, WorldConfig(split="train"), 3)
    world.reset()
    announced = []

    def announce(instructions, episode):
        announced.append(episode)
        return f"{episode:016x}"

    core = EnvRounds(world, Grid(), run_id=RUN, first_episode=first, max_episodes=episodes, announce=announce,
                     ignored=Ignored(lambda text: None))
    return core, announced


def act(core, episode, step, action=0):
    return SimpleNamespace(episode=episode, step=step, action=action)


def convert(msg):
    if not 0 <= msg.action < 13:
        raise Rejected(f"action {msg.action} out of range")
    return msg.action


def test_episodes_are_numbered_as_they_start_and_announced():
    core, announced = make_core(batch=3, episodes=4)
    for i in range(3):
        core.start_row(i)
    assert [r.episode for r in core.rows] == [7, 8, 9] and announced == [7, 8, 9] and core.may_start()
    info = core.info(1)
    assert (info.episode, info.step, info.run_id, info.instructions_digest) == (8, 0, RUN, f"{8:016x}")
    core.start_row(0)  # (a row whose episode ended)
    assert not core.may_start()


def test_a_round_takes_one_action_per_episode_and_counts_the_others():
    core, _ = make_core(batch=2)
    core.start_row(0), core.start_row(1)
    core.take_actions([act(core, 7, 0, 3), act(core, 7, 0, 4), act(core, 8, 1), act(core, 6, 0), act(core, 8, 0, 99)],
                      "action", convert)
    assert core.rows[0].action == 3 and core.rows[1].action is None and not core.answered()
    assert dict(core.ignored.counts) == {"action.duplicate": 1, "action.out_of_order": 1, "action.stale": 1,
                                         "action.invalid": 1}
    core.take_actions([act(core, 8, 0, 1)], "action", convert)
    live, _, done, _ = core.step()
    assert core.answered() is False and live == [0, 1] and [r.step for r in core.rows] == [1, 1]
    core.take_actions([act(core, 7, 0, 3)], "action", convert)  # a copy of the one applied
    assert core.ignored.counts["action.duplicate"] == 2


def test_an_episode_ends_at_its_terminal_observation_or_aborted():
    core, _ = make_core()
    core.start_row(0)
    expert = ExpertAgent("near-optimal")
    for _ in range(200):
        row = core.rows[0]
        core.take_actions([act(core, row.episode, row.step, int(expert.act(core.world)[0]))], "action", convert)
        _, reward, done, info = core.step()
        if done[0]:
            break
    _, terminal = core.terminal(0, reward, info)
    assert terminal.done and terminal.episode == 7 and terminal.step == core.rows[0].step
    summary = core.end_row(0, terminal)
    assert (summary.episode, summary.steps, summary.success, summary.aborted) == (7, terminal.step, terminal.success,
                                                                                  False)
    core.take_actions([act(core, 7, terminal.step - 1)], "action", convert)  # a copy of its last action
    assert core.ignored.counts == {"action.duplicate": 1}
    core.start_row(0)
    aborted = core.end_row(0, reason="no action")
    assert (aborted.episode, aborted.aborted, aborted.abort_reason, aborted.steps) == (8, True, "no action", 0)
    assert core.finished == 2 and core.aborted == 1 and core.live() == [] and core.unanswered() == []
    assert core.rows[0].key == (-1, 0)
