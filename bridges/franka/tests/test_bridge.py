"""The Franka bridge against a fake of its control library, on loopback (127.0.0.1 only; every
wait is bounded)."""

import queue
import socket
import time

import grpc
import pytest
from fake_controller import FakeController

from pacl_bridge.client import SessionClient, chunk, describe
from pacl_bridge.protocol import pb
from pacl_bridge.server import MAX_MESSAGE_BYTES, Server
from pacl_franka.bridge import BridgeConfig, FrankaRobot
from pacl_franka.operator import Operator
from pacl_franka.safety import SafetyLimits


class FakeCamera:
    def __init__(self, name, width, height):
        self.name, self.width, self.height = name, width, height
        self.frames = 0

    def read(self):
        self.frames += 1
        return bytes([self.frames % 256]) * (self.width * self.height * 3)


class FixedTeleop:
    def __init__(self, action):
        self.action = list(action)
        self.reads = 0

    def read(self):
        self.reads += 1
        return list(self.action)


@pytest.fixture
def bridge():
    made = []

    def make(**overrides):
        limits = overrides.pop("limits", SafetyLimits())
        teleop = overrides.pop("teleop", FixedTeleop([0.1, 0, 0, 0, 0, 0, 1]))
        config = BridgeConfig(identity="franka:test", task="pick_cup", watchdog_s=0.3, limits=limits, confirm_reset=False)
        for k, v in overrides.items():
            setattr(config, k, v)
        controller = FakeController()
        operator = Operator(show=lambda _: None)
        robot = FrankaRobot(config, controller, operator, [FakeCamera("wrist", 8, 6)], teleop)
        server = Server(robot)
        made.append(server)
        return server, robot, controller, operator

    yield make
    for server in made:
        server.stop(0)


def until_end(session, timeout=5.0):
    """The observations up to the episode's end, and the end."""
    observations = []
    deadline = time.monotonic() + timeout
    while True:
        msg = session.recv(max(0.01, deadline - time.monotonic()))
        kind = msg.WhichOneof("kind")
        if kind == "episode_end":
            return observations, msg.episode_end
        assert kind == "observation", msg
        observations.append(msg.observation)


def test_capabilities(bridge):
    server, *_ = bridge()
    caps = describe(server.address)
    assert caps.protocol_version == 1
    assert caps.identity == "franka:test"
    assert caps.task == "pick_cup"
    assert list(caps.arms) == ["robot0"]
    assert caps.action.dim == 7
    assert caps.action.meaning[0] == "robot0_dx" and caps.action.meaning[6] == "robot0_gripper"
    assert (caps.action.translation_scale_m, caps.action.rotation_scale_rad) == (0.05, 0.5)
    assert caps.control_hz == 20.0
    assert [(c.name, c.width, c.height) for c in caps.cameras] == [("wrist", 8, 6)]
    assert {k.name: k.dim for k in caps.observation_keys} == {
        "robot0_eef_pos": 3,
        "robot0_eef_quat": 4,
        "robot0_gripper_qpos": 2,
    }
    assert not caps.success_detector
    assert caps.demonstrator == pb.DEMONSTRATOR_TELEOPERATED
    assert caps.max_sessions == 1


def test_an_episode_of_chunks_runs_at_the_control_rate_and_the_operator_labels_it(bridge):
    server, robot, controller, operator = bridge()
    with SessionClient(server.address) as s:
        assert s.capabilities.identity == "franka:test"
        s.send(reset=pb.Reset(seed=3))
        first = s.recv().observation
        assert first.step == 0
        assert list(first.low_dim["robot0_eef_pos"].values) == pytest.approx([0.5, 0.0, 0.3])
        assert len(first.images) == 1 and len(first.images[0].data) == 8 * 6 * 3
        rows = [[0.1, 0.0, 0.0, 0.0, 0.0, 0.05, 1.0 if i >= 4 else -1.0] for i in range(8)]
        started = time.monotonic()
        s.send(chunk=chunk(0, rows))
        steps = [s.recv().observation for _ in rows]
        took = time.monotonic() - started
        assert [o.step for o in steps] == list(range(1, 9))
        # 8 actions at 20 Hz: 0.4 s, give or take the scheduler.
        assert 0.35 <= took < 2.0
        moves = controller.named("move_delta")
        assert len(moves) == 8
        for (_, dp, dr, duration), row in zip(moves, rows):
            assert dp == pytest.approx([row[0] * 0.05, row[1] * 0.05, row[2] * 0.05])
            assert dr == pytest.approx([0.0, 0.0, 0.05 * 0.5])
            assert duration == pytest.approx(0.05)
        assert controller.named("set_gripper") == [("set_gripper", True)]
        assert steps[-1].low_dim["robot0_eef_pos"].values[0] == pytest.approx(0.5 + 8 * 0.005)
        assert robot.clipped == 0
        operator.press("y")
        observations, end = until_end(s)
        assert observations == []
        assert end.outcome == pb.EPISODE_OUTCOME_SUCCESS
        assert end.labelled_by == pb.LABELLER_OPERATOR
        assert end.steps == 8
        assert controller.commands[-1] == ("hold",)


def test_the_horizon_ends_an_unlabelled_episode_as_unknown(bridge):
    server, _, controller, _ = bridge()
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0, max_steps=3))
        s.recv()
        s.send(chunk=chunk(0, [[0.0] * 7] * 5))
        observations, end = until_end(s)
        assert len(observations) == 2
        assert (end.outcome, end.labelled_by, end.steps) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, 3)
        assert end.reason.startswith("horizon")
        # The rest of the chunk is not executed.
        assert len(controller.named("move_delta")) == 3


def test_safety_limits_clip_speed_range_and_workspace(bridge):
    limits = SafetyLimits(workspace_min=(0.3, -0.3, 0.28), workspace_max=(0.7, 0.3, 0.6), max_linear_speed=0.25, max_angular_speed=1.0)
    server, robot, controller, _ = bridge(limits=limits)
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        s.recv()
        # Full speed in x: 0.05 m per step asked, 0.25 m/s × 0.05 s = 0.0125 m allowed. An entry
        # out of [-1, 1] is clamped; rotation 1.0 × 0.5 rad per step is 10 rad/s, limited to 1.
        s.send(chunk=chunk(0, [[1.0, 0.0, 0.0, 5.0, 0.0, 0.0, -1.0]]))
        s.recv()
        (_, dp, dr, _), = controller.named("move_delta")
        assert dp == pytest.approx([0.0125, 0.0, 0.0])
        assert dr == pytest.approx([0.05, 0.0, 0.0])
        # Down in z from 0.30 towards the floor at 0.28: never below it.
        s.send(chunk=chunk(1, [[0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0]] * 4))
        zs = [s.recv().observation.low_dim["robot0_eef_pos"].values[2] for _ in range(4)]
        assert zs == pytest.approx([0.2875, 0.28, 0.28, 0.28])
        assert min(z for z in zs) >= 0.28 - 1e-9
        assert robot.clipped == 5


def test_the_watchdog_holds_the_arm_when_no_action_comes(bridge):
    server, _, controller, _ = bridge()
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        s.recv()
        sent = time.monotonic()
        observations, end = until_end(s, timeout=3.0)
        waited = time.monotonic() - sent
        assert observations == []
        assert end.outcome == pb.EPISODE_OUTCOME_UNKNOWN
        assert end.reason.startswith("watchdog: no action within 300 ms")
        assert 0.25 <= waited < 1.5
        assert controller.commands[-1] == ("hold",)
        assert controller.named("move_delta") == []
        # The episode is over: a late chunk is refused, and the session goes on.
        s.send(chunk=chunk(0, [[0.0] * 7]))
        assert "no episode is running" in s.recv().error.message
        s.send(reset=pb.Reset(seed=1))
        assert s.recv().observation.step == 0


def test_a_client_stop_ends_the_episode_and_the_session(bridge):
    server, _, controller, _ = bridge()
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        s.recv()
        s.send(chunk=chunk(0, [[0.0] * 7]))
        s.recv()
        s.send(stop=pb.Stop(reason="test"))
        observations, end = until_end(s)
        assert (end.outcome, end.labelled_by, end.reason) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, "stopped: test")
        with pytest.raises(EOFError):
            s.recv(2.0)
    assert ("hold",) in controller.commands
    # The arm is free for the next session.
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        assert s.recv().observation.step == 0


def test_the_operator_stop_key_ends_the_episode_as_unknown(bridge):
    server, _, _, operator = bridge()
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        s.recv()
        s.send(chunk=chunk(0, [[0.0] * 7] * 40))
        s.recv()
        operator.press("x")
        observations, end = until_end(s)
        assert len(observations) < 39
        assert (end.outcome, end.labelled_by) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_OPERATOR)
        assert end.reason == "stopped by the operator"


def test_a_demonstration_carries_the_applied_actions(bridge):
    teleop = FixedTeleop([2.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    server, _, controller, operator = bridge(teleop=teleop)
    with SessionClient(server.address) as s:
        s.send(demonstrate=pb.Demonstrate(seed=0, operator="alice"))
        observations = [s.recv().observation for _ in range(3)]
        operator.press("n")
        more, end = until_end(s)
        steps = observations + more
        assert [o.step for o in steps] == list(range(len(steps)))
        # The teleoperator's 2.0 in x is limited like a policy's action: 0.25 m/s is 0.25 units.
        for o in steps:
            assert list(o.applied_action) == pytest.approx([0.25, 0, 0, 0, 0, 0, 1.0])
        assert (end.outcome, end.labelled_by) == (pb.EPISODE_OUTCOME_FAILURE, pb.LABELLER_OPERATOR)
        assert end.steps == len(steps)
        assert len(controller.named("move_delta")) >= len(steps)


def test_another_protocol_version_is_refused(bridge):
    server, *_ = bridge()
    with pytest.raises(grpc.RpcError) as refused:
        describe(server.address, version=2)
    assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "protocol version 2 is not served here" in refused.value.details()
    with pytest.raises(grpc.RpcError) as refused:
        SessionClient(server.address, version=7)
    assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "revision 1" in refused.value.details()


def test_a_second_session_is_refused_while_the_arm_is_in_use(bridge):
    server, *_ = bridge()
    with SessionClient(server.address):
        with pytest.raises(grpc.RpcError) as refused:
            SessionClient(server.address)
        assert refused.value.code() == grpc.StatusCode.RESOURCE_EXHAUSTED


def test_bad_messages_get_an_error_and_the_server_keeps_serving(bridge):
    server, *_ = bridge()
    # Garbage on the port: not HTTP/2.
    for garbage in (b"GET / HTTP/1.1\r\n\r\n", bytes(range(256)) * 4):
        with socket.create_connection(("127.0.0.1", server.port), timeout=2.0) as raw:
            raw.sendall(garbage)
            raw.settimeout(2.0)
            try:
                while raw.recv(4096):
                    pass
            except (socket.timeout, ConnectionResetError):
                pass
    assert describe(server.address).identity == "franka:test"
    # A message that does not decode ends its own stream.
    with grpc.insecure_channel(server.address) as ch:
        raw_session = ch.stream_stream("/pacl.robot.v1.Robot/Session")
        with pytest.raises(grpc.RpcError):
            list(raw_session(iter([b"\xff\xff\xff\xff\x0f"]), timeout=5.0))
    # Messages that decode but do not fit get an Error; the session goes on.
    with SessionClient(server.address) as s:
        s.send(chunk=chunk(0, [[0.0] * 7]))
        assert s.recv().error.code == pb.ERROR_CODE_INVALID
        s.send(reset=pb.Reset(seed=0))
        assert s.recv().observation.step == 0
        s.send(chunk=pb.ActionChunk(index=0, steps=1, actions=[0.0] * 6))
        assert "this robot's actions have 7 entries" in s.recv().error.message
        s.send(chunk=pb.ActionChunk(index=0, steps=0))
        assert "1 to 256" in s.recv().error.message
        s.send(chunk=pb.ActionChunk(index=0, steps=1, actions=[float("nan")] + [0.0] * 6))
        assert "action value nan" in s.recv().error.message
        s.send(hello=pb.Hello(protocol_version=1))
        assert "second Hello" in s.recv().error.message
        s.send(reset=pb.Reset(seed=0, mode=7))
        refused = s.recv().error
        assert (refused.code, refused.message) == (pb.ERROR_CODE_INVALID, "control mode 7")
        s.send(reset=pb.Reset(seed=0, mode=pb.CONTROL_MODE_ASYNC, blending=5))
        assert s.recv().error.message == "chunk blending 5"
        s.send(chunk=chunk(1, [[0.0] * 7]))
        assert s.recv().observation.step == 1
    # An oversized message: refused by gRPC, its stream ends, the server goes on.
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        s.recv()
        s.send(chunk=pb.ActionChunk(index=0, steps=1, actions=[0.0] * (MAX_MESSAGE_BYTES // 4 + 16)))
        with pytest.raises((grpc.RpcError, EOFError)):
            while True:
                s.recv(5.0)
    assert describe(server.address).identity == "franka:test"
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        assert s.recv().observation.step == 0


def test_recv_times_out_rather_than_hanging(bridge):
    server, *_ = bridge()
    with SessionClient(server.address) as s:
        with pytest.raises(queue.Empty):
            s.recv(0.2)


# -- async mode: the bridge's own control loop (pacl_bridge.realtime) ----------------------------


def async_reset(**fields):
    return pb.Reset(seed=0, mode=pb.CONTROL_MODE_ASYNC, **fields)


def executed(observations, end):
    """`(step, applied action)` of each async observation after the reset's, the end's too:
    the observation of step `k + 1` carries the action executed at step `k`."""
    return [(o.step, list(o.applied_action)) for o in [*observations, end.last]]


def after_last_move(controller):
    """The index of the command after the last `move_delta`."""
    return max(i for i, c in enumerate(controller.commands) if c[0] == "move_delta") + 1


def dx_rows(n, base=0.01):
    """`n` actions moving in x, row `k` by `base · (k + 1)` units, the gripper open."""
    return [[base * (k + 1), 0.0, 0.0, 0.0, 0.0, 0.0, -1.0] for k in range(n)]


def test_async_the_arm_waits_for_the_first_chunk_then_holds_at_the_control_rate(bridge):
    server, _, controller, _ = bridge(watchdog_s=2.0)
    with SessionClient(server.address) as s:
        s.send(reset=async_reset(max_steps=6))
        first = s.recv().observation
        assert (first.step, first.timestamp, list(first.applied_action)) == (0, 0.0, [])
        # Six periods with no chunk: the loop waits, no step, no observation.
        with pytest.raises(queue.Empty):
            s.recv(0.3)
        assert controller.commands == [("hold",), ("home",)]
        # The first chunk starts the robot's clock: its action is step 0's, at once.
        started = time.monotonic()
        s.send(chunk=chunk(0, dx_rows(1), start_time=0.0))
        observations, end = until_end(s)
        took = time.monotonic() - started
        steps = executed(observations, end)
        assert [k for k, _ in steps] == [1, 2, 3, 4, 5, 6]
        assert steps[0][1] == pytest.approx(dx_rows(1)[0])
        assert all(a == [0.0] * 6 + [-1.0] for _, a in steps[1:]), steps
        assert (end.outcome, end.labelled_by, end.reason) == (
            pb.EPISODE_OUTCOME_UNKNOWN,
            pb.LABELLER_NONE,
            "horizon: not labelled by the operator",
        )
        assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (6, 5, 0, 0)
        # Step 0 at the chunk, five periods of 50 ms after it, on the bridge's clock and ours;
        # the 300 ms wait is not on the robot's clock.
        stamps = [o.timestamp for o in observations] + [end.last.timestamp]
        assert all(t >= 0.05 * (k + 1) - 1e-6 for k, t in enumerate(stamps)), stamps
        assert stamps[0] < 0.2, stamps
        assert 0.25 - 0.01 <= took < 3.0, took
        # Held at the reset, homed, the one move, stopped when the queue ran out, held at the end.
        assert [c[0] for c in controller.commands] == ["hold", "home", "move_delta", "hold", "hold"]


def test_async_the_watchdog_ends_an_episode_whose_first_chunk_does_not_come(bridge):
    server, _, controller, _ = bridge()
    with SessionClient(server.address) as s:
        s.send(reset=async_reset())
        assert s.recv().observation.step == 0
        started = time.monotonic()
        # No observation before the end: the end is the first message after the reset's.
        end = s.recv(3.0).episode_end
        took = time.monotonic() - started
        assert (end.outcome, end.labelled_by) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE)
        assert end.reason == "watchdog: no first chunk within 300 ms of the reset; held"
        assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (1, 1, 0, 0)
        assert list(end.last.applied_action) == [0.0] * 7
        assert 0.3 - 0.01 <= took < 3.0, took
        # The arm never moved, and is held at the end.
        assert controller.commands == [("hold",), ("home",), ("hold",)]


def test_async_a_chunk_runs_in_order_and_the_fake_records_every_command(bridge):
    server, robot, controller, _ = bridge(watchdog_s=2.0)
    with SessionClient(server.address) as s:
        s.send(reset=async_reset(max_steps=13))
        s.recv()
        rows = [[0.1, 0.0, 0.0, 0.0, 0.0, 0.05, 1.0 if k >= 4 else -1.0] for k in range(8)]
        # Meant for steps 2..9: the first chunk starts the clock, steps 0 and 1 hold.
        s.send(chunk=chunk(0, rows, start_time=2 / 20))
        observations, end = until_end(s)
        steps = executed(observations, end)
        assert [k for k, _ in steps] == list(range(1, 14))
        assert steps[0][1] == steps[1][1] == [0.0] * 7
        for (_, action), row in zip(steps[2:10], rows):
            assert action == pytest.approx(row)
        # After the chunk: the hold, the gripper kept closed.
        assert all(a == [0.0] * 6 + [1.0] for _, a in steps[10:]), steps[10:]
        assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (13, 5, 0, 0)
        moves = controller.named("move_delta")
        assert len(moves) == 8
        for (_, dp, dr, duration), row in zip(moves, rows):
            assert dp == pytest.approx([row[0] * 0.05, 0.0, 0.0])
            assert dr == pytest.approx([0.0, 0.0, 0.05 * 0.5])
            assert duration == pytest.approx(0.05)
        # The arm stopped once when the queue ran out, and again at the end.
        assert controller.commands[after_last_move(controller) :] == [("hold",), ("hold",)]
        assert controller.named("set_gripper") == [("set_gripper", True)]
        assert end.last.low_dim["robot0_eef_pos"].values[0] == pytest.approx(0.5 + 8 * 0.005)
        assert robot.clipped == 0


def test_async_a_late_chunk_skips_its_past_steps_and_a_reordered_one_is_dropped(bridge):
    server, _, controller, _ = bridge(watchdog_s=2.0)
    with SessionClient(server.address) as s:
        s.send(reset=async_reset(max_steps=14))
        assert s.recv().observation.step == 0
        # The first chunk: step 0, then holds.
        s.send(chunk=chunk(0, dx_rows(1, base=0.05), start_time=0.0))
        seen = [s.recv().observation]
        while seen[-1].step < 3:
            seen.append(s.recv().observation)
        # Meant for steps 0..9, arriving with at least 0..2 executed.
        s.send(chunk=chunk(2, dx_rows(10), start_time=0.0))
        # An older index, after it: dropped whole though its steps are ahead.
        s.send(chunk=chunk(1, dx_rows(3, base=-0.02), start_time=12 / 20))
        observations, end = until_end(s)
        steps = executed(seen + observations, end)
        assert [k for k, _ in steps] == list(range(1, 15))
        assert steps[0][1] == pytest.approx(dx_rows(1, base=0.05)[0])
        ran = [(k - 1, a) for k, a in steps[1:] if a != [0.0] * 6 + [-1.0] and a != [0.0] * 7]
        assert ran, steps
        for k, action in ran:
            assert 3 <= k < 10, (k, action)
            assert action == pytest.approx(dx_rows(10)[k]), k
        assert [k for k, _ in ran] == list(range(ran[0][0], 10))
        assert (end.steps, end.chunks_late, end.chunks_dropped) == (14, 1, 1)
        assert end.held_steps == 14 - 1 - len(ran)
        assert len(controller.named("move_delta")) == 1 + len(ran)


@pytest.mark.parametrize(
    "blending, steps_5_6, step_7",
    [(pb.CHUNK_BLENDING_SWITCH, 0.2, 0.0), (pb.CHUNK_BLENDING_AVERAGE, 0.15, 0.1)],
)
def test_async_chunks_blend_by_switching_or_averaging(bridge, blending, steps_5_6, step_7):
    server, _, controller, _ = bridge(watchdog_s=2.0)
    with SessionClient(server.address) as s:
        s.send(reset=async_reset(max_steps=9, blending=blending))
        s.recv()
        # Both meant for steps ahead (3..7 and 5..6): the first starts the clock, step 3's tick
        # is 150 ms after it.
        s.send(chunk=chunk(0, [[0.1, 0, 0, 0, 0, 0, -1.0]] * 5, start_time=3 / 20))
        s.send(chunk=chunk(1, [[0.2, 0, 0, 0, 0, 0, -1.0]] * 2, start_time=5 / 20))
        observations, end = until_end(s)
        dx = [a[0] for _, a in executed(observations, end)]
        assert dx == pytest.approx([0.0, 0.0, 0.0, 0.1, 0.1, steps_5_6, steps_5_6, step_7, 0.0]), dx
        moved = [m[1][0] / 0.05 for m in controller.named("move_delta")]
        assert moved == pytest.approx([v for v in dx if v != 0.0])
        assert (end.chunks_late, end.chunks_dropped) == (0, 0)


def test_async_the_watchdog_holds_the_arm_a_watchdog_time_after_the_queue_ran_out(bridge):
    server, _, controller, _ = bridge()
    with SessionClient(server.address) as s:
        s.send(reset=async_reset())
        s.recv()
        s.send(chunk=chunk(0, dx_rows(2), start_time=3 / 20))
        observations, end = until_end(s, timeout=3.0)
        # Steps 3 and 4 ran; the queue was empty from step 4's tick (250 ms) on, and the first
        # tick 300 ms after it (550 ms, step 10) ended the episode.
        assert (end.outcome, end.labelled_by) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE)
        assert end.reason == "watchdog: no chunk within 300 ms of the queue running out; held"
        assert (end.steps, end.held_steps, end.chunks_late, end.chunks_dropped) == (11, 9, 0, 0)
        assert len(controller.named("move_delta")) == 2
        assert controller.commands[-1] == ("hold",)
        # A chunk decided before the client saw the end is ignored (no Error); a reset goes on.
        s.send(chunk=chunk(1, dx_rows(2), start_time=11 / 20))
        with pytest.raises(queue.Empty):
            s.recv(0.3)
        s.send(reset=pb.Reset(seed=1))
        assert s.recv().observation.step == 0
        s.send(chunk=chunk(0, [[0.0] * 7]))
        assert s.recv().observation.step == 1


def test_async_the_operator_stop_halts_at_once_and_the_client_stop_ends_the_session(bridge):
    server, _, controller, operator = bridge(watchdog_s=2.0)
    with SessionClient(server.address) as s:
        s.send(reset=async_reset())
        s.recv()
        s.send(chunk=chunk(0, dx_rows(40, base=0.001), start_time=3 / 20))
        while s.recv().observation.step < 5:
            pass
        operator.press("x")
        moves_then = len(controller.named("move_delta"))
        observations, end = until_end(s)
        assert (end.outcome, end.labelled_by, end.reason) == (
            pb.EPISODE_OUTCOME_UNKNOWN,
            pb.LABELLER_OPERATOR,
            "stopped by the operator",
        )
        # Held at once: at most the step already under way moved after the key; the ending
        # step is a hold (steps 0 to 2 were holds too).
        moves = controller.named("move_delta")
        assert len(moves) <= moves_then + 1
        assert end.steps < 40 and end.held_steps == 4 and len(moves) == end.steps - 4
        assert list(end.last.applied_action) == [0.0] * 6 + [-1.0]
        assert controller.commands[after_last_move(controller)] == ("hold",)
        # The next episode, stopped by the client before its first chunk: at once, with no
        # step, then the session ends.
        s.send(reset=async_reset())
        assert s.recv().observation.step == 0
        s.send(stop=pb.Stop(reason="test"))
        observations, end = until_end(s)
        assert observations == []
        assert (end.outcome, end.labelled_by, end.reason) == (pb.EPISODE_OUTCOME_UNKNOWN, pb.LABELLER_NONE, "stopped: test")
        assert (end.steps, end.held_steps, end.last.timestamp) == (0, 0, 0.0)
        with pytest.raises(EOFError):
            s.recv(2.0)
    with SessionClient(server.address) as s:
        s.send(reset=async_reset(max_steps=1))
        assert s.recv().observation.step == 0
        s.send(chunk=chunk(0, [[0.0] * 7]))
        end = s.recv(1.0).episode_end
        assert (end.steps, end.held_steps) == (1, 0)
