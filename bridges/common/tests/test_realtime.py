"""`pacl_bridge.realtime`, deterministically: the queue (the cases of pacl's
`sim_server::tests::chunks_join_the_queue_by_step_switching_or_averaging`) and the control loop
ticked by hand on a clock the test sets, with an actuator that records what it is asked; the
loop's own thread on a clock that only its sleep moves, and once on the wall clock."""

import math
import time

import numpy as np
import pytest

from pacl_bridge.protocol import pb
from pacl_bridge.realtime import POLL_S, ChunkQueue, End, Executed, RealtimeEpisode, start_step

HZ = 20.0


def rows(base, n, start=0):
    """`n` actions of 7 entries, row `k` all `base + 0.01 (start + k)`."""
    return [[base + 0.01 * (start + k)] * 7 for k in range(n)]


def queue_of(q):
    return [None if a is None else float(a[0]) for a in q.queue]


def f32(x):
    return float(np.float32(x))


def test_chunks_join_the_queue_by_step_switching_or_averaging():
    switch = ChunkQueue(7, pb.CHUNK_BLENDING_SWITCH)
    switch.join(0, 0, [[1.0] * 7] * 4, 0)
    switch.join(1, 2, [[0.0] * 7] * 4, 0)
    assert queue_of(switch) == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    average = ChunkQueue(7, pb.CHUNK_BLENDING_AVERAGE)
    average.join(0, 0, [[1.0] * 7] * 4, 0)
    average.join(1, 2, [[0.0] * 7] * 4, 0)
    assert queue_of(average) == [1.0, 1.0, 0.5, 0.5, 0.0, 0.0]
    # A chunk beyond the queue leaves a gap that holds; one of an older index is dropped.
    average.join(2, 8, [[0.25] * 7], 0)
    assert queue_of(average)[6:] == [None, None, 0.25]
    assert not average.join(1, 0, [[0.75] * 7], 0)
    assert average.counts() == dict(held_steps=0, chunks_late=0, chunks_dropped=1)
    # Late: with steps 0..3 executed, the first 3 of 4 actions are past; all 4 of the next.
    late = ChunkQueue(7, pb.CHUNK_BLENDING_SWITCH)
    late.join(0, 0, rows(0.1, 4), 3)
    assert queue_of(late) == [f32(0.13)]
    late.join(1, 0, rows(0.1, 2), 3)
    assert late.counts() == dict(held_steps=0, chunks_late=1, chunks_dropped=1)
    # Executing: the queued action, then the hold (zero motion, the gripper kept).
    hold = ChunkQueue(7, pb.CHUNK_BLENDING_SWITCH)
    hold.join(0, 0, [[0.5] * 6 + [-1.0]], 0)
    action, held = hold.next_action()
    assert (list(action), held) == ([0.5] * 6 + [-1.0], False)
    hold.executed(action)
    action, held = hold.next_action()
    assert (list(action), held) == ([0.0] * 6 + [-1.0], True)
    assert hold.held_steps == 1


def test_averaging_is_float32_and_two_arms_keep_both_grippers():
    q = ChunkQueue(14, pb.CHUNK_BLENDING_AVERAGE)
    q.join(0, 0, [[0.1] * 14], 0)
    q.join(1, 0, [[0.2] * 14], 0)
    action, _ = q.next_action()
    assert action.dtype == np.float32
    assert float(action[0]) == float(np.float32(0.5) * (np.float32(0.1) + np.float32(0.2)))
    q.executed([0.3] * 6 + [1.0] + [0.3] * 6 + [-1.0])
    hold, held = q.next_action()
    assert held and list(hold) == [0.0] * 6 + [1.0] + [0.0] * 6 + [-1.0]


def test_a_chunk_far_beyond_the_horizon_is_accepted_but_stores_nothing():
    q = ChunkQueue(7, pb.CHUNK_BLENDING_AVERAGE)
    assert q.join(0, 2**64 - 1, [[0.5] * 7], 0, limit=10)
    assert q.queue == [] and q.last_index == 0
    # Within the horizon only the actions for steps that can run are stored.
    assert q.join(1, 8, [[0.5] * 7] * 5, 0, limit=10)
    assert queue_of(q) == [None] * 8 + [0.5, 0.5]


def test_start_steps_round_as_pacl_does():
    assert [start_step(t, HZ) for t in (0.0, 0.05, 0.024, 0.025, 0.125, 0.0749)] == [0, 1, 0, 1, 3, 1]
    assert start_step(-1.0, HZ) == 0 and start_step(float("nan"), HZ) == 0
    assert start_step(math.inf, HZ) == 2**64 - 1


class FakeActuator:
    """Records every call; its observation's `low_dim["n"]` counts the steps it took."""

    def __init__(self, success_at=None):
        self.calls = []
        self.asked = None
        self.success_at = success_at

    def _obs(self):
        obs = pb.Observation()
        obs.low_dim["n"].values.append(len([c for c in self.calls if c[0] in ("execute", "hold")]))
        return obs

    def execute(self, action):
        self.calls.append(("execute", tuple(action)))
        done = self.success_at is not None and len(self.calls) >= self.success_at
        end = End(pb.EPISODE_OUTCOME_SUCCESS, pb.LABELLER_DETECTOR, "success") if done else None
        return Executed(self._obs(), action, end)

    def hold(self, action):
        self.calls.append(("hold", tuple(action)))
        return Executed(self._obs(), action)

    def poll(self):
        asked, self.asked = self.asked, None
        return asked

    def halt(self):
        self.calls.append(("halt",))

    def observe(self):
        return self._obs()


class Clock:
    def __init__(self):
        self.now = 100.0

    def __call__(self):
        return self.now


HORIZON_END = End(pb.EPISODE_OUTCOME_FAILURE, pb.LABELLER_DETECTOR, "horizon")


def episode(horizon=8, blending=pb.CHUNK_BLENDING_SWITCH, watchdog_s=None, actuator=None):
    """A loop ticked by hand: returns it, its actuator, the messages it sent and the clock."""
    sent, clock = [], Clock()
    actuator = actuator or FakeActuator()
    loop = RealtimeEpisode(
        actuator, 7, HZ, horizon, HORIZON_END, blending, lambda m: sent.append(m) or True, clock, watchdog_s=watchdog_s
    )
    loop.start(pb.Observation(), run=False)
    return loop, actuator, sent, clock


def run_ticks(loop, clock, n):
    for _ in range(n):
        clock.now = loop.next_tick()
        loop.watch()
        loop.tick()


def wait(loop, clock, seconds):
    """Moves the clock by `seconds` in polls, watching and ticking as the loop's thread would
    if a tick were due; returns whether a tick became due."""
    for _ in range(round(seconds / POLL_S)):
        clock.now += POLL_S
        loop.watch()
        if loop.next_tick() is not None:
            return True
        loop.tick()
    return False


def applied(sent):
    """`(step, first entry of the applied action)` of every message after the reset's."""
    out = []
    for m in sent[1:]:
        o = m.observation if m.WhichOneof("kind") == "observation" else m.episode_end.last
        out.append((o.step, round(o.applied_action[0], 4)))
    return out


def test_the_episode_waits_for_its_first_chunk_then_step_0_runs_at_once():
    loop, actuator, sent, clock = episode(horizon=4)
    assert sent[0].observation.step == 0 and sent[0].observation.timestamp == 0.0
    # Ten periods with no chunk: no step due, none executed, no observation, no hold counted.
    assert loop.next_tick() is None
    assert not wait(loop, clock, 10 / HZ)
    assert len(sent) == 1 and actuator.calls == []
    # The first chunk, for step 0, arrives 0.5 s after the reset: step 0 is due at once.
    arrived = clock.now
    loop.chunk(0, 0.0, rows(0.1, 1))
    assert loop.next_tick() == pytest.approx(arrived)
    run_ticks(loop, clock, 4)
    assert [c[0] for c in actuator.calls] == ["execute"] + ["hold"] * 3 + ["halt"]
    assert applied(sent) == [(1, 0.1), (2, 0.0), (3, 0.0), (4, 0.0)]
    kinds = [m.WhichOneof("kind") for m in sent]
    assert kinds == ["observation"] * 4 + ["episode_end"]
    # The robot's clock starts one period before step 0: the wait is not on it.
    stamps = [m.observation.timestamp for m in sent[1:4]] + [sent[4].episode_end.last.timestamp]
    assert stamps == pytest.approx([0.05, 0.1, 0.15, 0.2])
    end = sent[-1].episode_end
    assert (end.outcome, end.labelled_by, end.reason, end.steps) == (
        pb.EPISODE_OUTCOME_FAILURE,
        pb.LABELLER_DETECTOR,
        "horizon",
        4,
    )
    # Step 0 ran the chunk's action, neither held nor late; the three holds after it count.
    assert (end.held_steps, end.chunks_late, end.chunks_dropped) == (3, 0, 0)
    assert loop.over and loop.next_tick() is None
    # A chunk after the end is ignored, with no message.
    loop.chunk(1, 0.0, rows(0.1, 2))
    assert len(sent) == 5


def test_a_first_chunk_for_later_steps_starts_the_clock_and_holds_until_them():
    loop, actuator, sent, clock = episode(horizon=4)
    wait(loop, clock, 0.2)
    # Any chunk with actions is accepted before the first step: this one's are for steps 2, 3.
    loop.chunk(5, 2 / HZ, rows(0.1, 2))
    run_ticks(loop, clock, 4)
    assert applied(sent) == [(1, 0.0), (2, 0.0), (3, 0.1), (4, 0.11)]
    end = sent[-1].episode_end
    assert (end.held_steps, end.chunks_late, end.chunks_dropped) == (2, 0, 0)


def test_a_chunk_runs_in_order_then_the_hold_keeps_its_gripper():
    loop, actuator, sent, clock = episode(horizon=6)
    chunk = [[0.1 * (k + 1)] * 6 + [1.0] for k in range(4)]
    loop.chunk(0, 0.0, chunk)
    run_ticks(loop, clock, 6)
    executed = [c[1] for c in actuator.calls if c[0] == "execute"]
    assert executed == [tuple(np.float32(v) for v in row) for row in chunk]
    holds = [c[1] for c in actuator.calls if c[0] == "hold"]
    assert holds == [(0.0,) * 6 + (1.0,)] * 2
    assert applied(sent) == [(1, 0.1), (2, 0.2), (3, 0.3), (4, 0.4), (5, 0.0), (6, 0.0)]
    end = sent[-1].episode_end
    assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (6, 2, 0, 0)


def test_a_late_chunk_skips_its_past_steps_and_a_reordered_one_is_dropped():
    loop, actuator, sent, clock = episode(horizon=10)
    loop.chunk(0, 0.0, rows(0.3, 1))
    run_ticks(loop, clock, 3)
    # Meant for steps 0..7, arriving with 0..2 executed: 3..7 run, at their own steps.
    loop.chunk(1, 0.0, rows(0.1, 8))
    # An older index, arriving after it: dropped whole, though its steps are ahead.
    loop.chunk(0, 0.5, rows(0.5, 3))
    # All of its steps past: dropped.
    loop.chunk(2, 0.0, rows(0.7, 2))
    run_ticks(loop, clock, 7)
    assert applied(sent) == [(1, 0.3), (2, 0.0), (3, 0.0)] + [(k + 1, round(0.1 + 0.01 * k, 4)) for k in range(3, 8)] + [
        (9, 0.0),
        (10, 0.0),
    ]
    end = sent[-1].episode_end
    assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (10, 4, 1, 2)


@pytest.mark.parametrize(
    "blending, expected, held",
    [
        # Chunk 0 for steps 1..6 (0.1), the first (step 0, due at once, holds), chunk 1 for
        # steps 3..5 (0.3), sent before step 1: switching drops chunk 0's step 6, averaging
        # keeps it.
        (pb.CHUNK_BLENDING_SWITCH, [0.0, 0.1, 0.1, 0.3, 0.3, 0.3, 0.0], 2),
        (pb.CHUNK_BLENDING_AVERAGE, [0.0, 0.1, 0.1, 0.2, 0.2, 0.2, 0.1], 1),
    ],
)
def test_switch_and_average_blending(blending, expected, held):
    loop, actuator, sent, clock = episode(horizon=7, blending=blending)
    loop.chunk(0, 1 / HZ, [[0.1] * 7] * 6)
    loop.chunk(1, 3 / HZ, [[0.3] * 7] * 3)
    run_ticks(loop, clock, 7)
    assert [a for _, a in applied(sent)] == pytest.approx(expected, abs=1e-6)
    end = sent[-1].episode_end
    assert (end.held_steps, end.chunks_late, end.chunks_dropped) == (held, 0, 0)


def test_the_watchdog_ends_the_episode_a_watchdog_time_after_the_queue_ran_out():
    loop, actuator, sent, clock = episode(horizon=100, watchdog_s=0.3)
    loop.chunk(0, 0.0, rows(0.1, 2))
    # Steps 0, 1 from the chunk (the queue runs out at step 1's tick, t = 0.1 on the robot's
    # clock), then holds until the first tick at least 0.3 s later: t = 0.4, step 7.
    run_ticks(loop, clock, 10)
    end = sent[-1].episode_end
    assert (end.outcome, end.labelled_by) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE)
    assert end.reason == "watchdog: no chunk within 300 ms of the queue running out; held"
    assert (end.steps, end.held_steps) == (8, 6)
    assert actuator.calls[-1] == ("halt",)
    # A fresh chunk restarts it: queued steps never trip it, however long they last.
    loop, actuator, sent, clock = episode(horizon=12, watchdog_s=0.3)
    loop.chunk(0, 0.0, rows(0.1, 8))
    run_ticks(loop, clock, 6)
    loop.chunk(1, 6 / HZ, rows(0.2, 4))
    run_ticks(loop, clock, 6)
    assert sent[-1].episode_end.reason == "horizon"


def test_the_watchdog_ends_an_episode_whose_first_chunk_does_not_come():
    loop, actuator, sent, clock = episode(horizon=100, watchdog_s=0.3)
    clock.now = 100.29
    loop.watch()
    loop.tick()
    assert loop.next_tick() is None and len(sent) == 1 and actuator.calls == []
    # 300 ms after the reset: the clock starts now and the end is due at once, step 0 a hold.
    clock.now = 100.3
    loop.watch()
    assert loop.next_tick() == pytest.approx(100.3)
    loop.tick()
    end = sent[-1].episode_end
    assert (end.outcome, end.labelled_by) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE)
    assert end.reason == "watchdog: no first chunk within 300 ms of the reset; held"
    assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (1, 1, 0, 0)
    assert end.last.timestamp == pytest.approx(0.05)
    assert list(end.last.applied_action) == [0.0] * 7
    assert actuator.calls == [("hold", (0.0,) * 7), ("halt",)]
    assert len(sent) == 2 and loop.next_tick() is None
    loop.chunk(0, 0.0, rows(0.1, 2))
    assert len(sent) == 2
    # A first chunk within the time: its queue keeps the episode going past the reset's 300 ms.
    loop, actuator, sent, clock = episode(horizon=4, watchdog_s=0.3)
    assert not wait(loop, clock, 0.25)
    loop.chunk(0, 0.0, rows(0.1, 4))
    run_ticks(loop, clock, 4)
    end = sent[-1].episode_end
    assert (end.reason, end.steps, end.held_steps) == ("horizon", 4, 0)


def test_an_operators_end_halts_at_once_and_ends_at_the_next_tick():
    loop, actuator, sent, clock = episode(horizon=20)
    loop.chunk(0, 0.0, rows(0.1, 10))
    run_ticks(loop, clock, 3)
    actuator.asked = End(pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_OPERATOR, "stopped by the operator")
    loop.watch()
    assert actuator.calls[-1] == ("halt",)
    run_ticks(loop, clock, 3)
    assert [c[0] for c in actuator.calls] == ["execute"] * 3 + ["halt", "hold", "halt"]
    end = sent[-1].episode_end
    assert (end.outcome, end.labelled_by, end.reason) == (
        pb.EPISODE_OUTCOME_UNKNOWN,
        pb.LABELLER_OPERATOR,
        "stopped by the operator",
    )
    assert (end.steps, end.held_steps) == (4, 1)
    # The ending step is the hold, with the gripper of the last action executed.
    assert list(end.last.applied_action) == [0.0] * 6 + [pytest.approx(0.12)]
    assert len(sent) == 5
    # Before the first chunk: the key halts at once and starts the clock, the end is due now.
    loop, actuator, sent, clock = episode(horizon=20)
    assert not wait(loop, clock, 0.2)
    actuator.asked = End(pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_OPERATOR, "stopped by the operator")
    loop.watch()
    assert actuator.calls == [("halt",)] and len(sent) == 1
    assert loop.next_tick() == pytest.approx(clock.now)
    loop.tick()
    end = sent[-1].episode_end
    assert (end.labelled_by, end.reason, end.steps, end.held_steps) == (
        pb.LABELLER_OPERATOR,
        "stopped by the operator",
        1,
        1,
    )
    assert end.last.timestamp == pytest.approx(0.05)
    assert [c[0] for c in actuator.calls] == ["halt", "hold", "halt"]


def test_a_success_ends_it_and_a_stop_ends_it_at_once():
    loop, actuator, sent, clock = episode(horizon=20, actuator=FakeActuator(success_at=2))
    loop.chunk(0, 0.0, rows(0.1, 4))
    run_ticks(loop, clock, 4)
    end = sent[-1].episode_end
    assert (end.outcome, end.reason, end.steps, end.held_steps) == (pb.EPISODE_OUTCOME_SUCCESS, "success", 2, 0)
    loop, actuator, sent, clock = episode(horizon=20)
    loop.chunk(0, 0.0, rows(0.1, 1))
    run_ticks(loop, clock, 2)
    clock.now += 0.02
    loop.stop("test")
    end = sent[-1].episode_end
    assert (end.outcome, end.labelled_by, end.reason, end.steps) == (
        pb.EPISODE_OUTCOME_UNKNOWN,
        pb.LABELLER_NONE,
        "stopped: test",
        2,
    )
    assert end.held_steps == 1 and list(end.last.applied_action) == []
    assert end.last.timestamp == pytest.approx(0.12)
    run_ticks(loop, clock, 0)
    assert loop.next_tick() is None
    # Stopped before its first chunk: no step, the robot's clock never started.
    loop, actuator, sent, clock = episode(horizon=20)
    assert not wait(loop, clock, 0.2)
    loop.stop("test")
    end = sent[-1].episode_end
    assert (end.reason, end.steps, end.held_steps, end.last.timestamp) == ("stopped: test", 0, 0, 0.0)
    assert actuator.calls == [("halt",)] and len(sent) == 2
    loop.chunk(0, 0.0, rows(0.1, 1))
    loop.tick()
    assert len(sent) == 2 and loop.next_tick() is None


class SleepClock(Clock):
    """A clock that only the loop's sleep moves (each sleep also yields to the test's thread)."""

    def sleep(self, seconds):
        self.now += seconds
        time.sleep(0.0002)


def threaded(clock, horizon, watchdog_s=None):
    sent, actuator = [], FakeActuator()
    loop = RealtimeEpisode(
        actuator,
        7,
        HZ,
        horizon,
        HORIZON_END,
        pb.CHUNK_BLENDING_SWITCH,
        lambda m: sent.append(m) or True,
        clock,
        clock.sleep,
        watchdog_s=watchdog_s,
    )
    loop.start(pb.Observation())
    return loop, actuator, sent


def until(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.001)


def test_the_loops_thread_waits_for_the_first_chunk_then_ticks_on_its_schedule():
    clock = SleepClock()
    loop, actuator, sent = threaded(clock, horizon=4)
    # A second on the loop's clock with no chunk: nothing executed, nothing sent.
    until(lambda: clock.now >= 101.0)
    assert len(sent) == 1 and actuator.calls == []
    loop.chunk(0, 0.0, rows(0.1, 2))
    loop.join(timeout=5.0)
    assert sent[-1].WhichOneof("kind") == "episode_end", sent[-1]
    assert applied(sent) == [(1, 0.1), (2, 0.11), (3, 0.0), (4, 0.0)]
    # Step 0 within a poll of the chunk's arrival, the next ones on their slots.
    stamps = [m.observation.timestamp for m in sent[1:-1]] + [sent[-1].episode_end.last.timestamp]
    assert all((k + 1) / HZ - 1e-9 <= t <= (k + 1) / HZ + POLL_S + 1e-9 for k, t in enumerate(stamps)), stamps
    end = sent[-1].episode_end
    assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (4, 2, 0, 0)
    # A client's stop while it waits ends it, and its thread.
    loop, actuator, sent = threaded(SleepClock(), horizon=4)
    until(lambda: loop.clock.now >= 100.2)
    loop.stop("test")
    assert not loop._thread.is_alive()
    end = sent[-1].episode_end
    assert (end.reason, end.steps, end.held_steps, end.last.timestamp) == ("stopped: test", 0, 0, 0.0)


def test_the_loops_thread_ends_an_episode_with_no_first_chunk_within_a_poll_of_its_watchdog():
    clock = SleepClock()
    loop, actuator, sent = threaded(clock, horizon=100, watchdog_s=0.3)
    loop.join(timeout=5.0)
    end = sent[-1].episode_end
    assert end.reason == "watchdog: no first chunk within 300 ms of the reset; held"
    assert (end.steps, end.held_steps) == (1, 1)
    assert 100.3 - 1e-9 <= clock.now <= 100.3 + POLL_S + 1e-9, clock.now
    assert actuator.calls == [("hold", (0.0,) * 7), ("halt",)]


def test_the_loops_thread_keeps_the_control_rate_on_the_wall_clock():
    sent = []
    actuator = FakeActuator()
    loop = RealtimeEpisode(actuator, 7, HZ, 6, HORIZON_END, pb.CHUNK_BLENDING_SWITCH, lambda m: sent.append(m) or True)
    started = time.monotonic()
    loop.start(pb.Observation())
    loop.chunk(0, 2 / HZ, rows(0.1, 2))
    loop.join(timeout=5.0)
    took = time.monotonic() - started
    assert sent[-1].WhichOneof("kind") == "episode_end", sent[-1]
    # Step 0 at the chunk's arrival, then five periods of 50 ms on the bridge's clock and ours.
    assert 0.25 - 1e-3 <= took < 3.0, took
    stamps = [m.observation.timestamp for m in sent[1:-1]] + [sent[-1].episode_end.last.timestamp]
    assert all(s >= 0.05 * (k + 1) - 1e-6 for k, s in enumerate(stamps)), stamps
    assert applied(sent) == [(1, 0.0), (2, 0.0), (3, 0.1), (4, 0.11), (5, 0.0), (6, 0.0)]
