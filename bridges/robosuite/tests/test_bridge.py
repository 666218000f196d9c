"""The robosuite bridge on loopback (127.0.0.1; bounded waits): one Lift environment, as pacl's
client would drive it."""

import queue

import grpc
import numpy as np
import pytest

from pacl_bridge.client import SessionClient, chunk, describe
from pacl_bridge.protocol import pb
from pacl_bridge.server import Server
from pacl_robosuite.bridge import RobosuiteRobot, task_name


@pytest.fixture(scope="module")
def lift():
    robot = RobosuiteRobot("lift")
    server = Server(robot)
    yield server, robot
    server.stop(0)


def low_dim(o):
    return {k: list(v.values) for k, v in o.low_dim.items()}


def test_capabilities_name_robosuites_keys_with_pacls_dimensions(lift):
    server, _ = lift
    caps = describe(server.address)
    assert (caps.identity, caps.task) == ("robosuite:lift", "lift")
    assert list(caps.arms) == ["robot0"]
    assert caps.action.dim == 7 and caps.action.meaning[6] == "robot0_gripper"
    assert (caps.action.translation_scale_m, caps.action.rotation_scale_rad) == (0.05, 0.5)
    assert caps.control_hz == 20.0
    assert caps.max_steps == 400
    # pacl's lift task has exactly these (`pacl tasks show lift`).
    assert {k.name: k.dim for k in caps.observation_keys} == {
        "robot0_eef_pos": 3,
        "robot0_eef_quat": 4,
        "robot0_gripper_qpos": 2,
        "object": 10,
    }
    assert caps.success_detector and caps.demonstrator == pb.DEMONSTRATOR_NONE


def test_one_episode_with_seeds_and_the_horizon(lift):
    server, _ = lift
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=7, max_steps=5))
        first = s.recv().observation
        assert first.step == 0
        s.send(chunk=chunk(0, [[0.0, 0.0, 0.5, 0.0, 0.0, 0.0, -1.0]] * 3))
        steps = [s.recv().observation for _ in range(3)]
        assert [o.step for o in steps] == [1, 2, 3]
        z = [o.low_dim["robot0_eef_pos"].values[2] for o in [first, *steps]]
        assert all(b > a for a, b in zip(z, z[1:])), z  # the arm rises
        s.send(chunk=chunk(1, [[0.0] * 7] * 4))
        more = s.recv().observation
        assert more.step == 4
        end = s.recv().episode_end
        assert (end.outcome, end.labelled_by, end.reason, end.steps) == (
            pb.EPISODE_OUTCOME_FAILURE,
            pb.LABELLER_DETECTOR,
            "horizon",
            5,
        )
        # The same seed gives the same start; another seed another one.
        s.send(reset=pb.Reset(seed=7))
        again = s.recv().observation
        s.send(reset=pb.Reset(seed=8))
        other = s.recv().observation
        assert low_dim(again) == low_dim(first)
        assert low_dim(other)["object"] != low_dim(first)["object"]
        s.send(chunk=chunk(0, [[0.0] * 6]))
        assert "7 entries" in s.recv().error.message


def test_a_recorded_state_restores_and_the_success_check_is_robosuites(lift):
    server, robot = lift
    env = robot.env
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=3))
        s.recv()
        s.send(chunk=chunk(0, [[0.3, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]] * 2))
        s.recv()
        s.recv()
        state = env.sim.get_state().flatten()
        model = env.sim.model.get_xml()
        # A step's observation reads kinematics from before its last physics substep; a restored
        # state's are its own (as in robomimic's reset_to): compare with those.
        env.sim.forward()
        recorded = {k: list(v) for k, v in robot._low_dim(env._get_observations(force_update=True)).items()}
        s.send(reset=pb.Reset(seed=11))
        s.recv()
        s.send(reset=pb.Reset(seed=11, initial_state=list(state), initial_model=model))
        restored = s.recv().observation
        for key, values in recorded.items():
            assert low_dim(restored)[key] == pytest.approx(values, abs=1e-6), key
        s.send(reset=pb.Reset(seed=0, initial_state=[0.0] * 5))
        assert "flattened MuJoCo state has" in s.recv().error.message
        # The cube lifted 0.2 m in the state: robosuite's own check says success after one step.
        lifted = np.array(state)
        address = env.sim.model.get_joint_qpos_addr("cube_joint0")[0]
        lifted[1 + address + 2] += 0.2
        s.send(reset=pb.Reset(seed=3, initial_state=list(lifted)))
        s.recv()
        s.send(chunk=chunk(0, [[0.0] * 7] * 3))
        end = s.recv().episode_end
        assert (end.outcome, end.labelled_by, end.reason, end.steps) == (
            pb.EPISODE_OUTCOME_SUCCESS,
            pb.LABELLER_DETECTOR,
            "success",
            1,
        )


def test_stop_and_another_version(lift):
    server, _ = lift
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=0))
        s.recv()
        s.send(stop=pb.Stop(reason="done"))
        end = s.recv().episode_end
        assert (end.outcome, end.reason) == (pb.EPISODE_OUTCOME_UNKNOWN, "stopped: done")
    with pytest.raises(grpc.RpcError) as refused:
        describe(server.address, version=2)
    assert refused.value.code() == grpc.StatusCode.FAILED_PRECONDITION


def test_task_names():
    assert task_name("PickPlaceCan") == "can" and task_name("tool_hang") == "tool_hang"
    with pytest.raises(ValueError, match="not served by this bridge"):
        task_name("stack")


def test_an_async_episode_runs_on_the_bridges_clock_to_its_end_with_the_counts(lift):
    server, _ = lift
    up = [0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0]
    late = [[0.01 * (k + 1), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0] for k in range(10)]
    with SessionClient(server.address) as s:
        s.send(reset=pb.Reset(seed=7, max_steps=12, mode=pb.CONTROL_MODE_ASYNC))
        first = s.recv().observation
        assert (first.step, list(first.applied_action)) == (0, [])
        # Four periods with no chunk: the loop waits for the first, no step is executed.
        with pytest.raises(queue.Empty):
            s.recv(0.2)
        # For steps 3..5: the first chunk starts the clock, steps 0 to 2 hold.
        s.send(chunk=chunk(0, [up] * 3, start_time=3 / 20))
        seen = [first]
        while seen[-1].step < 7:
            seen.append(s.recv().observation)
        # Meant for steps 0..9, with at least 0..6 executed: late. Then an older index: dropped.
        s.send(chunk=chunk(1, late, start_time=0.0))
        s.send(chunk=chunk(0, [[-1.0] * 7] * 4, start_time=8 / 20))
        while True:
            msg = s.recv(5.0)
            if msg.WhichOneof("kind") == "episode_end":
                end = msg.episode_end
                break
            seen.append(msg.observation)
        seen.append(end.last)
        assert [o.step for o in seen] == list(range(13))
        # The observation of step k + 1 carries the action executed at step k.
        ran = {o.step - 1: list(o.applied_action) for o in seen[1:]}
        assert ran[0] == ran[1] == ran[2] == [0.0] * 7
        for k in (3, 4, 5):
            assert ran[k] == up
        from_late = [k for k in range(6, 12) if ran[k][0] != 0.0]
        assert from_late and from_late == list(range(from_late[0], 10)), ran
        for k in from_late:
            assert ran[k] == pytest.approx(late[k])
        assert all(ran[k] == [0.0] * 6 + [1.0] for k in range(6, 12) if k not in from_late)
        z = [o.low_dim["robot0_eef_pos"].values[2] for o in seen]
        assert z[6] > z[3], z  # the queued actions moved the arm up
        assert (end.outcome, end.labelled_by, end.reason, end.steps) == (
            pb.EPISODE_OUTCOME_FAILURE,
            pb.LABELLER_DETECTOR,
            "horizon",
            12,
        )
        assert (end.held_steps, end.chunks_late, end.chunks_dropped) == (12 - 3 - len(from_late), 1, 1)
        # On the robot's clock, which started one period before step 0: the wait is not on it.
        assert seen[1].timestamp < 0.2, seen[1].timestamp
        assert end.last.timestamp >= 12 / 20 - 1e-6
