"""Animated bodies in Rerun recordings (issue 50): both tasks' bodies at every policy step, read back from the .rrd."""

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from apps.play import StandStill, record_episodes
from sim.quat import quat_rotate, quat_yaw


def columns(path, entity, component):
    """(step, values) of an entity's non-static ``component`` column in the recording."""
    store = RrdReader(path).stream().collect()
    steps, values = [], []
    for ch in store.stream().filter(content=entity, is_static=False):
        rb = ch.to_record_batch()
        if component in rb.schema.names:
            steps += rb.column("step").to_pylist()
            values += rb.column(component).to_pylist()
    order = np.argsort(steps)
    return np.asarray(steps)[order], [values[i] for i in order]


def static_entities(path):
    store = RrdReader(path).stream().collect()
    return {str(ch.entity_path) for ch in store.stream().filter(is_static=True)}


def test_quaternion_helpers_match_a_hand_rotation():
    q = torch.tensor(
        [0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)], dtype=torch.float32
    )  # 90 degrees about z
    torch.testing.assert_close(quat_rotate(q, torch.tensor([1.0, 0.0, 0.0])), torch.tensor([0.0, 1.0, 0.0]))
    assert float(quat_yaw(q)) == pytest.approx(np.pi / 2)


def test_the_drone_recording_has_its_body_moving_and_each_rotors_thrust(tmp_path):
    from sim.drone.env import DroneEnvConfig, DroneRacingEnv

    env = DroneRacingEnv(DroneEnvConfig(), 3, track="circle", device="cpu")
    path = tmp_path / "fly.rrd"
    record_episodes(
        env, StandStill(4), path, bodies=2
    )  # zero actions: half of the full thrust, twice its weight
    steps, xyz = columns(path, "/bodies/env0/body", "Transform3D:translation")
    assert steps[0] == 0 and len(steps) > 5 and list(steps) == list(range(len(steps)))
    heights = [v[0][2] for v in xyz]
    assert max(heights) > heights[0] + 0.5  # it climbs until it leaves the arena (then resets)
    _, arrows = columns(path, "/bodies/env1/markers/thrust", "Arrows3D:vectors")
    assert len(arrows[0]) == 4 and all(np.linalg.norm(v) > 0 for v in arrows[0])
    assert {"/bodies/env0/body/box", "/bodies/env0/body/cylinder"} <= static_entities(path)
    assert not any(e.startswith("/bodies/env2") for e in static_entities(path))  # bodies=2: envs 0 and 1 only


@pytest.fixture(scope="module")
def quadruped_env():
    from sim.quadruped.env import QuadrupedEnv, QuadrupedEnvConfig
    from sim.quadruped.terrain import TerrainConfig

    cfg = QuadrupedEnvConfig(
        terrain=TerrainConfig(num_rows=1, types=("flat",)),
        episode_length_s=0.3,
        spawn="validation",
        random_initial_episode_length=False,
    )
    return QuadrupedEnv(cfg, 2, "cpu")


def test_the_quadruped_recording_has_every_link_its_feet_and_the_command(quadruped_env, tmp_path):
    env = quadruped_env
    geometry = env.body_geometry()
    assert geometry["names"][0] == "base" and "LF_SHANK" in geometry["names"] and len(geometry["names"]) == 13
    assert len(geometry["shapes"]["sphere"]["body"]) == 4  # the feet
    path = tmp_path / "walk.rrd"
    record_episodes(env, StandStill(12), path, bodies=1)
    steps, base = columns(path, "/bodies/env0/base", "Transform3D:translation")
    _, shank = columns(path, "/bodies/env0/LF_SHANK", "Transform3D:translation")
    assert len(steps) == env.max_episode_length + 1 and len(shank) == len(steps)
    first = np.asarray(base[0][0])
    np.testing.assert_allclose(first[:2], env.terrain.tile_center(0, 0)[:2], atol=1.0)  # its tile, +-1 m
    assert 0.1 < np.linalg.norm(np.asarray(shank[0][0]) - first) < 0.8  # a shank is a leg's length away
    _, feet = columns(path, "/bodies/env0/markers/feet", "Points3D:positions")
    _, colours = columns(path, "/bodies/env0/markers/feet", "Points3D:colors")
    assert len(feet[-1]) == 4 and max(p[2] for p in feet[-1]) < first[2]  # feet below the base
    red, grey = 0xE62828FF, 0x787878FF  # touching / in the air (RGBA)
    assert (
        colours[0] == [grey] * 4 and colours[len(colours) // 2] == [red] * 4
    )  # spawned above, then standing
    _, command = columns(path, "/bodies/env0/markers/command", "Arrows3D:vectors")
    assert len(command) == len(steps) and len(command[0]) == 1


def test_captured_states_give_the_bodies_the_simulation_has(quadruped_env):
    """Forward kinematics of captured states (training trajectories) puts every link where the simulation has it;
    the envs' own state stays as it was."""
    env = quadruped_env
    env.reset()
    for _ in range(5):
        env.step(torch.zeros(env.num_envs, 12))
    live = env.body_poses().clone()
    states = env.capture()
    from_states = env.state_body_poses(torch.cat([states, states]))  # more states than envs: in chunks
    assert from_states.shape == (4, 13, 7)
    for half in (from_states[:2], from_states[2:]):
        torch.testing.assert_close(half[..., :3], live[..., :3], atol=2e-4, rtol=0)
        dots = (half[..., 3:] * live[..., 3:]).sum(-1).abs()
        torch.testing.assert_close(dots, torch.ones_like(dots), atol=1e-4, rtol=0)
    torch.testing.assert_close(env.body_poses(), live)


def one_shape(body: int, size: list[float], position: list[float]) -> dict:
    """One shape of ``Bodies.body_geometry`` on ``body``, unrotated in its frame."""
    return {"body": [body], "size": [size], "position": [position], "quaternion": [[0.0, 0.0, 0.0, 1.0]]}


def test_the_strobe_puts_each_shape_where_its_body_and_frame_say():
    from viz.strobe import body_polygons, shape_mesh

    turn = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)], np.float32)  # 90 degrees about z
    geometry = {
        "names": ["base", "wheel"],
        "shapes": {
            "box": one_shape(0, [1.0, 0.5, 0.25], [0.0, 0.0, 0.0]),
            "sphere": one_shape(1, [0.2, 0.0, 0.0], [1.0, 0.0, 0.0]),
        },
    }
    poses = np.array([[2.0, 0.0, 1.0, *turn], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]], np.float32)
    polygons = body_polygons(geometry, poses)
    box = np.concatenate([p for p, b in polygons if b == 0])
    np.testing.assert_allclose(box.min(0), [1.5, -1.0, 0.75], atol=1e-6)  # x and y swapped by the turn
    np.testing.assert_allclose(box.max(0), [2.5, 1.0, 1.25], atol=1e-6)
    ball = np.concatenate([p for p, b in polygons if b == 1])
    np.testing.assert_allclose(np.linalg.norm(ball - [1.0, 0.0, 0.0], axis=1), 0.2, atol=1e-6)
    vertices, faces = shape_mesh("cylinder", np.array([0.1, 0.3, 0.0]))
    np.testing.assert_allclose(np.abs(vertices[:, 2]), 0.3, atol=1e-6)
    assert len(faces) == 2 + len(vertices) // 2  # two caps and a side per edge
    with pytest.raises(ValueError, match="unknown shape kind"):
        shape_mesh("cone", np.zeros(3))


def test_the_strobe_draws_a_png_and_refuses_poses_of_the_wrong_shape(tmp_path):
    from viz.strobe import write_strobe

    geometry = {"names": ["base"], "shapes": {"box": one_shape(0, [0.3, 0.2, 0.1], [0.0, 0.0, 0.0])}}
    t = np.linspace(0.0, 3.0, 40, dtype=np.float32)
    poses = np.zeros((40, 1, 7), np.float32)
    poses[:, 0, 0], poses[:, 0, 2], poses[:, 0, 6] = t, 0.5, 1.0
    xx, yy = np.meshgrid(np.arange(-2.0, 6.0, 0.5), np.arange(-2.0, 2.0, 0.5), indexing="ij")
    vertices = np.stack([xx.ravel(), yy.ravel(), np.zeros(xx.size)], 1).astype(np.float32)
    n = yy.shape[1]
    triangles = np.array([[i, i + 1, i + n] for i in range(xx.size - n - 1)], np.int32)
    colours = np.full((len(vertices), 3), 120, np.uint8)
    scene = {"mesh": {"vertices": vertices, "triangles": triangles, "colors": colours}}
    path = write_strobe(tmp_path / "still.png", geometry, poses, scene, frames=5)
    from PIL import Image

    image = np.asarray(Image.open(path).convert("L"))
    assert image.shape[0] > 200 and (image < 128).mean() > 0.001  # drawn, not blank
    with pytest.raises(ValueError, match="poses must be"):
        write_strobe(tmp_path / "bad.png", geometry, poses[:, 0])
