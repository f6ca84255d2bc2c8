"""``ttrs animate`` and ``ttrs workspace`` (ttrs_jax.animate_cli, ttrs_jax.drawing): the drawn
geometry against the kinematics, images of the requested size that show something, and bad input
refused with one line."""

import numpy as np
import pytest
from matplotlib.animation import writers
from PIL import Image

import ttrs_jax as tj
from ttrs_jax.animate_cli import WORKSPACE_Z, workspace_slices
from ttrs_jax.cli import main
from ttrs_jax.drawing import chain_geometry, chain_points
from ttrs_jax.rotations import euler_zyx_matrix


def test_drawn_chains_match_the_kinematics():
    robot = tj.paper_robot()
    geometry = chain_geometry(robot)
    rng = np.random.default_rng(3)
    for _ in range(5):
        pose = np.concatenate([rng.uniform(-0.05, 0.05, 2), [0.5], rng.uniform(-0.2, 0.2, 3)])
        joints = np.asarray(tj.inverse_kinematics(robot, pose))
        h, c, a = chain_points(geometry, joints)
        # Guiding points from the pose itself (eq. 2): A_i = o + R p_i.
        expected = pose[:3] + np.asarray(tj.platform_point_offsets(robot)) @ np.asarray(
            euler_zyx_matrix(pose[3:])
        ).T
        np.testing.assert_allclose(a, expected, atol=1e-12)
        np.testing.assert_allclose(np.linalg.norm(a - c, axis=1), float(robot.rod_length), rtol=1e-12)
        np.testing.assert_allclose(h[:, 2], 0.0, atol=1e-15)  # horizontal sliders on the base
        np.testing.assert_allclose((c - h)[:, :2], 0.0, atol=1e-15)  # columns vertical
        np.testing.assert_allclose(geometry.platform_weights @ a, pose[:3], atol=1e-12)
        c_ref, a_ref = tj.chain_points(robot, joints)
        np.testing.assert_allclose(c, np.asarray(c_ref), atol=1e-12)
        np.testing.assert_allclose(a, np.asarray(a_ref), atol=1e-12)


def test_workspace_slice_against_the_closed_form_reach():
    # Level platform: A_i = o + r e'_i and cos u_i = (R - A_i . e_i) / l (eq. 3-4), in NumPy.
    robot = tj.paper_robot()
    axis = np.linspace(-0.4, 0.4, 41)
    conditioning, margin = workspace_slices(robot, axis, [(0.0, 0.0, 0.0)])
    geometry = chain_geometry(robot)
    x, y = np.meshgrid(axis, axis)
    centre = np.stack([x, y, np.full_like(x, WORKSPACE_Z)], axis=-1)[..., None, :]
    offsets = np.asarray(tj.platform_point_offsets(robot))
    cos_u = (float(robot.base_radius) - np.sum((centre + offsets) * geometry.radial, axis=-1)) / float(
        robot.rod_length
    )
    reachable = np.all(cos_u**2 < 1.0, axis=-1)
    assert 0.2 < reachable.mean() < 0.8  # the grid covers the edge of the workspace
    np.testing.assert_array_equal(np.isfinite(margin[0]), reachable)
    np.testing.assert_array_equal(np.isfinite(conditioning[0]), reachable)
    sines = np.sqrt(np.clip(1.0 - cos_u**2, 0.0, None)).min(axis=-1)
    np.testing.assert_allclose(margin[0][reachable], np.degrees(np.arcsin(sines[reachable])), atol=1e-9)
    inside = conditioning[0][reachable]
    assert np.all((inside >= 0.0) & (inside <= 1.0))
    # At the centre the three chains are alike: well conditioned; at the reach's edge a rod lies
    # flat and the conditioning drops towards 0.
    centre_value = conditioning[0][20, 20]
    assert centre_value > 0.5
    edge = reachable & (sines < 0.05)
    assert edge.any() and np.all(conditioning[0][edge] < 0.2 * centre_value)


def _frames(path):
    image = Image.open(path)
    frames = []
    for k in range(image.n_frames):
        image.seek(k)
        frames.append(np.asarray(image.convert("RGB"), dtype=float))
    return image.size, frames


def test_animate_writes_a_gif_of_the_requested_size(tmp_path, capsys):
    out = tmp_path / "motion.gif"
    # 4.712 s at 2 frames/s and 4x speed: frames at 0, 2, 4 s.
    argv = ["animate", "helix", "--out", str(out), "--fps", "2", "--speed", "4", "--size", "320x200"]
    assert main(argv) == 0
    size, frames = _frames(out)
    assert size == (320, 200) and len(frames) == 3
    assert all(f.std() > 10 for f in frames)  # a drawing, not a blank page
    assert np.abs(frames[1] - frames[0]).mean() > 0.5  # the robot moved
    printed = capsys.readouterr().out
    assert "3 frames, t = 0 .. 4 s" in printed and f"wrote {out}" in printed


def test_workspace_writes_a_png_of_the_requested_size(tmp_path, capsys):
    out = tmp_path / "ws.png"
    argv = ["workspace", "--out", str(out), "--grid", "21", "--angles-deg", "0,0,0", "0,20,0",
            "--size", "480x300"]
    assert main(argv) == 0
    image = np.asarray(Image.open(out).convert("RGB"), dtype=float)
    assert image.shape == (300, 480, 3) and image.std() > 10
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("psi, theta, phi = 0, 0, 0 deg:") and "% of the grid reachable" in lines[0]


BAD = [
    (["animate", "--out", "{tmp}/m.txt"], "must be a .gif or an .mp4 file"),
    (["animate", "--out", "{tmp}/m.gif", "--fps", "0"], "--fps must be finite and in [1, 60]"),
    (["animate", "--out", "{tmp}/m.gif", "--size", "big"], "--size must be WIDTHxHEIGHT"),
    (["animate", "--out", "{tmp}/m.gif", "--size", "20x20"], "--size width and height"),
    (["animate", "--out", "{tmp}/m.gif", "--speed", "0.001"], "frames"),
    (["animate", "{tmp}/missing.csv", "--out", "{tmp}/m.gif"], "missing.csv"),
    (["animate", "{tmp}/far.csv", "--out", "{tmp}/m.gif"], "far.csv: sample 0"),
    (["workspace", "--out", "{tmp}/ws.gif"], "must be a .png, .pdf or .svg file"),
    (["workspace", "--out", "{tmp}/ws.png", "--angles-deg", "0,0"], "psi,theta,phi"),
    (["workspace", "--out", "{tmp}/ws.png", "--angles-deg", "0,95,0"], "[-90, 90]"),
    (["workspace", "--out", "{tmp}/ws.png", "--grid", "3"], "--grid must be"),
]


@pytest.mark.parametrize(("argv", "message"), BAD, ids=[" ".join(a[:3]) for a, _ in BAD])
def test_bad_input_is_one_line_and_no_file(tmp_path, capsys, argv, message):
    t = np.linspace(0.0, 1.0, 11)
    far = np.column_stack([t, np.full_like(t, 2.0), np.zeros_like(t), np.full_like(t, 0.5),
                           *[np.zeros_like(t)] * 3])
    np.savetxt(tmp_path / "far.csv", far, delimiter=",", header="t,X,Y,Z,psi,theta,phi", comments="")
    argv = [a.format(tmp=tmp_path) for a in argv]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("ttrs: error: ") and message in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["far.csv"]


@pytest.mark.skipif(writers.is_available("ffmpeg"), reason="ffmpeg is installed here")
def test_mp4_without_ffmpeg_is_one_line(tmp_path, capsys):
    assert main(["animate", "--out", str(tmp_path / "m.mp4")]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "ffmpeg (for .mp4) is not installed" in err
