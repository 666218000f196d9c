"""`async` mode on a bridge: the robot's own control loop, with the semantics of pacl's
`sim_server::Realtime` (docs/robot.md, "`async` mode"; the proto's `ControlMode`).

After the reset's observation (step 0, timestamp 0) the episode **waits for its first accepted
chunk**: no step is executed, no observation goes out, nothing is counted as held, so the
client's first decision (the longest: nothing is queued behind it) costs the robot no step.
The chunk's arrival starts the robot's clock: `t0` is set one period before it, so that control
step `s` (0, 1, ...) is executed at `t0 + (s + 1) / control_hz`, step 0 at once, and the
observation after step `s` carries the timestamp `(s + 1) / control_hz` on that clock (the wait
is not on it). Each step executes the action queued for it or, if none, the **hold** (zero
motion, each arm's gripper as last commanded; zeros before the first action), and the
observation after it goes out carrying the action executed. A chunk's action `k` is meant for
step `round(start_time · control_hz) + k`:

- its actions for steps already executed are skipped (the chunk is **late**);
- a chunk whose index is not above the last accepted one is **dropped** (reordered, repeated),
  and so is one whose every action is past (before the first step, any chunk with actions is
  accepted);
- `CHUNK_BLENDING_SWITCH` replaces the queued actions from the chunk's first step on,
  `CHUNK_BLENDING_AVERAGE` averages the overlap entry by entry (0.5 / 0.5, in float32 as pacl
  does) and appends the rest;
- a chunk that arrives after the episode ended is ignored until the next reset.

The `EpisodeEnd` carries `held_steps`, `chunks_late` and `chunks_dropped`.

A bridge supplies an `Actuator` (how to execute one action, how to hold, what its operator
asks, how to stop the robot) and a session hands its chunks to the `RealtimeEpisode`. The clock
and the sleep are injected (the Franka bridge's own), and `tick()` can be driven by hand, so
that tests need not depend on wall time.
"""

import logging
import math
import threading
import time
from dataclasses import dataclass

import numpy as np

from .protocol import pb
from .server import episode_end, message

log = logging.getLogger("pacl_bridge")

# Each arm's action is 7 entries, its gripper last (pacl's and robomimic's OSC_POSE layout).
ARM_DIM = 7
GRIPPER = 6
# How often the loop looks at its actuator's operator (and at a stop) between ticks.
POLL_S = 0.005


@dataclass(frozen=True)
class End:
    """How an episode ended, as an `EpisodeEnd` says it."""

    outcome: int
    labelled_by: int
    reason: str


@dataclass
class Executed:
    """What one control step did: the observation after it, the action the robot executed (its
    own limits applied) and, where this step ended the episode, how."""

    observation: object
    applied: list
    end: End = None


class Actuator:
    """The bridge-specific part of the loop. Never called concurrently: the loop's thread calls
    it, and a client's `Stop` (`observe`, `halt`) waits for the step under way."""

    def execute(self, action):
        """Executes one queued action (a list of `dim` floats) as one control step; returns
        `Executed` (its observation's step, timestamp and applied action are the loop's)."""
        raise NotImplementedError

    def hold(self, action):
        """Holds for one control step: `action` is the hold (zero motion, the grippers as last
        commanded). Returns `Executed`."""
        raise NotImplementedError

    def poll(self):
        """An `End` asked for now (an operator's key), or None. Called every `POLL_S` between
        ticks."""
        return None

    def halt(self):
        """Stop the robot now: the episode ends, or is about to."""

    def observe(self):
        """The robot's observation now (for an episode stopped between steps)."""
        raise NotImplementedError


def start_step(start_time, control_hz):
    """`round(start_time · control_hz)` as pacl's `f64::round` (half away from zero) and its
    saturating cast to `u64` compute it: negative and NaN give 0."""
    x = start_time * control_hz
    if math.isnan(x) or x <= 0:
        return 0
    if math.isinf(x):
        return 2**64 - 1
    whole = math.floor(x)
    return int(whole) + (1 if x - whole >= 0.5 else 0)


class ChunkQueue:
    """`sim_server::Realtime`'s queue: `queue[j]` is the action for step `next + j` (None where no
    chunk gave one), with the hold and the counts."""

    def __init__(self, dim, blending):
        self.dim = dim
        self.blending = blending
        self.queue = []
        self.last_index = None
        self.hold = np.zeros(dim, dtype=np.float32)
        self.held_steps = 0
        self.chunks_late = 0
        self.chunks_dropped = 0

    def join(self, index, start, rows, next_step, limit=None):
        """Queues `rows` (the first meant for step `start`) with `next_step` the next step to
        execute; returns whether the chunk was accepted. `limit`: the first step that will never
        run (the horizon), beyond which nothing is stored (pacl's queue would hold those actions
        unexecuted; here a chunk far in the future costs no memory)."""
        if self.last_index is not None and index <= self.last_index:
            # Reordered or repeated: a later chunk is already queued.
            self.chunks_dropped += 1
            return False
        self.last_index = index
        steps = len(rows)
        skip = max(0, next_step - start)
        if skip >= steps:
            self.chunks_dropped += 1
            return False
        if skip > 0:
            self.chunks_late += 1
        offset = start + skip - next_step
        if self.blending == pb.CHUNK_BLENDING_SWITCH:
            del self.queue[offset:]
        room = steps - skip if limit is None else min(steps - skip, max(0, limit - next_step - offset))
        if room == 0:
            return True
        while len(self.queue) < offset:
            self.queue.append(None)
        for j, row in enumerate(rows[skip : skip + room]):
            action = np.asarray(row, dtype=np.float32)
            at = offset + j
            if at >= len(self.queue):
                self.queue.append(action)
            elif self.queue[at] is None:
                self.queue[at] = action
            else:
                self.queue[at] = np.float32(0.5) * (self.queue[at] + action)
        return True

    def has_actions(self):
        return any(a is not None for a in self.queue)

    def next_action(self):
        """`(action, held)` for the next step, counting a hold."""
        action = self.queue.pop(0) if self.queue else None
        if action is None:
            self.held_steps += 1
            return self.hold.copy(), True
        return action, False

    def executed(self, applied):
        """The hold follows the action executed: zero motion, its grippers kept."""
        self.hold = np.zeros(self.dim, dtype=np.float32)
        for k in range(GRIPPER, self.dim, ARM_DIM):
            self.hold[k] = applied[k]

    def counts(self):
        return dict(held_steps=self.held_steps, chunks_late=self.chunks_late, chunks_dropped=self.chunks_dropped)


class RealtimeEpisode:
    """One async episode's control loop, on its own thread (`start`), or ticked by hand
    (`start(..., run=False)`, then `watch()` and `tick()` at `next_tick()`, for tests).

    It waits after the reset's observation until a chunk is accepted; that chunk's arrival is
    step 0's tick (`t0` = its arrival less one period; the loop's thread, polling every
    `POLL_S` while it waits, runs it within a poll), and step `s` follows at `t0 + (s + 1) /
    control_hz`. `horizon`: steps after which it ends with `horizon_end`. `watchdog_s` (None:
    none) ends the episode, as a hold, `unknown`, labelled by nobody, when

    - before the first chunk: none is accepted within this long of the reset. The clock then
      starts (`t0` one period before that moment) and the end goes out at once: step 0 is
      that hold, the end's `steps` is 1;
    - after it: with no queued action left, no chunk is accepted within this long of the queue
      running out (the observation after its last action), at the first tick that late. Its
      times are the ticks' slots on the loop's schedule, not when the thread woke.

    An operator's end while waiting starts the clock the same way (the end goes out at once,
    step 0 its hold); a client's `stop()` while waiting ends the episode with no step.
    """

    def __init__(
        self,
        actuator,
        dim,
        control_hz,
        horizon,
        horizon_end,
        blending,
        send,
        clock=time.monotonic,
        sleep=time.sleep,
        watchdog_s=None,
    ):
        self.actuator = actuator
        self.control_hz = control_hz
        self.period = 1.0 / control_hz
        self.horizon = horizon
        self.horizon_end = horizon_end
        self.send = send
        self.clock = clock
        self.sleep = sleep
        self.watchdog_s = watchdog_s
        self.queue = ChunkQueue(dim, blending)
        # Steps whose action was taken from the queue: the next chunk joins from here.
        self.steps = 0
        # The robot's clock: None until the first chunk is accepted (or the episode ends while
        # waiting for it), then one period before step 0's tick.
        self.t0 = None
        self._reset_at = None
        self._dry_at = None
        self._asked = None
        # An end the loop decided itself (the first chunk's watchdog), sent at the next tick.
        self._ending = None
        self._over = False
        self._lock = threading.Lock()  # the queue, the counts, `_over`
        self._acting = threading.Lock()  # the actuator and the messages it leads to
        self._thread = None

    @property
    def over(self):
        return self._over

    def start(self, first, run=True):
        """Sends the reset's observation `first` (step 0, time 0); the episode then waits for
        its first chunk."""
        self._reset_at = self.clock()
        first.step, first.timestamp = 0, 0.0
        del first.applied_action[:]
        if not self.send(message(observation=first)):
            self._over = True
            return
        if run:
            self._thread = threading.Thread(target=self._run, name="pacl-realtime", daemon=True)
            self._thread.start()

    def chunk(self, index, start_time, rows):
        """Joins a chunk (rows of `dim` values, checked by the caller) to the queue; ignored once
        the episode is over."""
        with self._lock:
            if self._over:
                return
            start = start_step(start_time, self.control_hz)
            if self.queue.join(index, start, rows, self.steps, limit=self.horizon):
                now = self.clock()
                if self.t0 is None:
                    # The first chunk: step 0 runs now.
                    self._start_clock(now)
                # An accepted chunk is fresh: the watchdog starts again when its actions run out.
                self._dry_at = None if self.queue.has_actions() else now

    def _start_clock(self, now):
        """Starts the robot's clock so that step 0's slot (`t0 + period`) is `now`."""
        self.t0 = now - self.period

    def next_tick(self):
        """When the next step is due, on `clock`; None while the episode waits for its first
        chunk, and once it is over."""
        t0 = self.t0
        return None if self._over or t0 is None else t0 + self.period * (self.steps + 1)

    def watch(self):
        """Asks the actuator whether its operator ended the episode: if so the robot is halted
        at once, and the end goes out at the next tick as that step's message (a hold). While
        the episode waits for its first chunk it also checks that watchdog; either end then
        starts the clock now, so that the next tick is due at once."""
        with self._acting:
            if self._over:
                return
            if self._asked is None:
                asked = self.actuator.poll()
                if asked is not None:
                    self._asked = asked
                    self.actuator.halt()
            with self._lock:
                if self._over or self.t0 is not None:
                    return
                now = self.clock()
                overdue = self.watchdog_s is not None and now - self._reset_at >= self.watchdog_s - 1e-9
                if self._asked is None and overdue:
                    ms = self.watchdog_s * 1000
                    self._ending = End(
                        pb.EPISODE_OUTCOME_UNKNOWN,
                        pb.LABELLER_NONE,
                        f"watchdog: no first chunk within {ms:.0f} ms of the reset; held",
                    )
                if self._asked is not None or self._ending is not None:
                    self._start_clock(now)

    def tick(self):
        """Executes the next step (a queued action or the hold) and sends what followed. Does
        nothing while the episode waits for its first chunk (`next_tick()` is None): no step
        runs before it, and a hand-driven test may tick through the wait."""
        with self._acting:
            with self._lock:
                if self._over or self.t0 is None:
                    return
                # The watchdog reads the loop's schedule, not the time the tick came: a step's
                # time is its slot, whatever the scheduler's jitter.
                now = self.t0 + self.period * (self.steps + 1)
                ending = self._asked or self._ending
                if ending is None and self._watchdog_due(now):
                    ms = self.watchdog_s * 1000
                    ending = End(
                        pb.EPISODE_OUTCOME_UNKNOWN,
                        pb.LABELLER_NONE,
                        f"watchdog: no chunk within {ms:.0f} ms of the queue running out; held",
                    )
                if ending is None:
                    action, held = self.queue.next_action()
                else:
                    # The episode ends at this step: nothing queued is executed any more.
                    action, held = self.queue.hold.copy(), True
                    self.queue.held_steps += 1
                self.steps += 1
                step = self.steps
                if self._dry_at is None and not self.queue.has_actions():
                    self._dry_at = now
            row = [float(v) for v in action]
            # The observation is stamped when its step's action is applied (as pacl's
            # `sim_server` does): the actuator's and the cameras' time after it is latency, not
            # jitter of the control period.
            applied_at = self.clock() - self.t0
            done = self.actuator.hold(row) if held else self.actuator.execute(row)
            with self._lock:
                self.queue.executed(done.applied)
            end = ending or done.end
            if end is None and step >= self.horizon:
                end = self.horizon_end
            obs = done.observation
            obs.step, obs.timestamp = step, applied_at
            obs.applied_action[:] = [float(v) for v in done.applied]
            if end is None:
                if not self.send(message(observation=obs)):
                    with self._lock:
                        self._over = True
                return
            with self._lock:
                self._over = True
                counts = self.queue.counts()
            self.actuator.halt()
            self.send(episode_end(obs, end.outcome, end.labelled_by, end.reason, **counts))
            log.info("async episode ended after %d steps: %s (%s)", step, end.reason, counts)

    def _watchdog_due(self, now):
        return (
            self.watchdog_s is not None
            and self._dry_at is not None
            and not self.queue.has_actions()
            and now - self._dry_at >= self.watchdog_s - 1e-9
        )

    def stop(self, reason):
        """The client's `Stop`: ends the episode at once, `unknown`, labelled by nobody (the
        last observation is the robot's now, with the steps executed; before the first chunk,
        step 0 at timestamp 0)."""
        with self._acting:
            with self._lock:
                if self._over:
                    return
                self._over = True
                counts = self.queue.counts()
            self.actuator.halt()
            last = self.actuator.observe()
            last.step = self.steps
            last.timestamp = 0.0 if self.t0 is None else self.clock() - self.t0
            del last.applied_action[:]
            self.send(episode_end(last, pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, f"stopped: {reason}", **counts))
        self.join()

    def abandon(self):
        """Ends the loop without a message (the client left, or started another episode)."""
        with self._lock:
            self._over = True
        self.join()

    def join(self, timeout=5.0):
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout)

    def _run(self):
        try:
            while not self._over:
                due = self.next_tick()
                if due is None:
                    # Waiting for the first chunk: its arrival, the operator or the watchdog
                    # starts the clock.
                    self.watch()
                    if self.next_tick() is None and not self._over:
                        self.sleep(POLL_S)
                    continue
                while not self._over:
                    self.watch()
                    left = due - self.clock()
                    if left <= 0:
                        break
                    self.sleep(min(left, POLL_S))
                self.tick()
        except Exception as e:
            log.exception("the async control loop failed; the robot is halted")
            with self._lock:
                self._over = True
            try:
                self.actuator.halt()
            finally:
                self.send(message(error=pb.Error(message=f"the bridge's control loop failed: {e}")))
