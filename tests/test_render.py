"""Tests for dreamsteer_jax.sim.render (pure-JAX ray caster) and dreamsteer_jax.eval.video.

One scene (tests/assets/render_test_scene.xml) with every primitive type; the compiled
``mjx.forward`` + render function is shared by the whole module (one trace each).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # only for the optional MuJoCo-renderer comparison

import chex
import imageio.v2 as iio2
import imageio.v3 as iio
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mujoco import mjx

from dreamsteer_jax.eval import video
from dreamsteer_jax.sim import render as R

SCENE = os.path.join(os.path.dirname(__file__), "assets", "render_test_scene.xml")
VIEWS = ("left", "right", "wrist", "down")
H = W = 64
HAND = slice(7, 11)  # hand_x, hand_y, hand_z (slides), hand_yaw
HAND_UP = np.array([0.0, 0.0, 0.5, 0.0])  # hand at z = 1 m: out of the external views


@pytest.fixture(scope="module")
def model():
    return mujoco.MjModel.from_xml_path(SCENE)


@pytest.fixture(scope="module")
def static(model):
    return R.build_render_static(model, R.RenderConfig(height=H, width=W, views=VIEWS, depth=True))


@pytest.fixture(scope="module")
def sim(model, static):
    """Compiled (qpos, rgba) -> rendered outputs + camera poses, single and vmapped."""
    mx = mjx.put_model(model)
    d0 = mjx.make_data(mx)

    def fn(qpos, rgba):
        d = mjx.forward(mx, d0.replace(qpos=qpos))
        rgb, depth = R.render_data(static, d, rgba)
        seg = R.segmentation_data(static, d, rgba)
        return dict(rgb=rgb, depth=depth, seg=seg, cam_xpos=d.cam_xpos, cam_xmat=d.cam_xmat)

    single = jax.jit(chex.assert_max_traces(fn, n=1))
    batched = jax.jit(chex.assert_max_traces(lambda q, c: jax.vmap(fn, (0, None))(q, c), n=1))
    rgba = jnp.asarray(static.geom_rgba, jnp.float32)
    return single, batched, rgba


def qpos_with(model, marker=None, hand=HAND_UP):
    q = np.array(model.qpos0, np.float32)
    if marker is not None:
        q[:3] = marker
    q[HAND] = hand
    return jnp.asarray(q)


def gid(model, name):
    return mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, name)


# ----------------------------------------------------------------------------- basics


def test_shapes_dtypes_and_determinism(model, sim):
    single, _, rgba = sim
    q = qpos_with(model)
    out = single(q, rgba)
    assert out["rgb"].shape == (len(VIEWS), H, W, 3) and out["rgb"].dtype == jnp.uint8
    assert out["depth"].shape == (len(VIEWS), H, W) and out["depth"].dtype == jnp.float32
    assert out["seg"].shape == (len(VIEWS), H, W) and out["seg"].dtype == jnp.int32
    again = single(q, rgba)
    for k in ("rgb", "depth", "seg"):
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(again[k]))
    # Something is drawn and the images are not flat.
    assert np.asarray(out["rgb"]).reshape(len(VIEWS), -1).std(axis=1).min() > 5


@pytest.mark.parametrize("preset", sorted(R.PRESETS))
def test_presets_output_shapes(model, preset):
    cfg = R.PRESETS[preset]
    st_ = R.build_render_static(model, cfg)
    data = mujoco.MjData(model)
    rgb, depth = jax.eval_shape(lambda: R.render_data(st_, data))
    assert rgb.shape == (len(cfg.views), cfg.height, cfg.width, 3) and rgb.dtype == jnp.uint8
    assert depth is None  # presets render no depth


def test_vmap_matches_single(model, sim):
    single, batched, rgba = sim
    qs = jnp.stack(
        [
            qpos_with(model, marker=(0.0, 0.1, 0.3), hand=(0.0, 0.0, 0.0, 0.0)),
            qpos_with(model, marker=(-0.1, -0.1, 0.25), hand=(-0.2, 0.1, -0.1, 0.8)),
            qpos_with(model, marker=(0.2, 0.0, 0.2)),
        ]
    )
    out_b = batched(qs, rgba)
    for i in range(qs.shape[0]):
        out_i = single(qs[i], rgba)
        # float32 shading batched or not may differ in the last bit, which can flip a uint8
        # rounding: allow one intensity level, on almost no pixels (seen: 1 of 49,152)
        rgb_b, rgb_i = np.asarray(out_b["rgb"][i], np.int32), np.asarray(out_i["rgb"], np.int32)
        np.testing.assert_allclose(rgb_b, rgb_i, atol=1, rtol=0)
        assert np.mean(rgb_b != rgb_i) < 1e-3
        np.testing.assert_array_equal(np.asarray(out_b["seg"][i]), np.asarray(out_i["seg"]))
        np.testing.assert_allclose(np.asarray(out_b["depth"][i]), np.asarray(out_i["depth"]), atol=1e-4)  # 0.1 mm
    # Different states give different images (the batch is not broadcast from one element).
    assert np.any(np.asarray(out_b["rgb"][0]) != np.asarray(out_b["rgb"][1]))


# ----------------------------------------------------------------------------- geometry


@settings(max_examples=12, deadline=None)
@given(
    x=st.floats(-0.25, 0.25),
    y=st.floats(-0.25, 0.25),
    z=st.floats(0.2, 0.35),
)
def test_marker_appears_where_projected(model, static, sim, x, y, z):
    """The red marker sphere is seen (in red, by segmentation) at the pixel project() gives,
    in every view where it is in the image and nothing nearer covers that pixel."""
    seen_in = _check_marker(model, static, sim, (x, y, z), HAND_UP)
    assert "left" in seen_in, seen_in  # nothing can cover it there


@pytest.mark.parametrize("hand", [(0.0, 0.0, 0.0, 0.0), (-0.3, 0.2, -0.1, 0.0), (0.2, 0.3, 0.1, 1.2)])
def test_marker_under_moving_wrist_camera(model, static, sim, hand):
    """Marker 0.2 m below the wrist camera, for several hand poses: seen at its projection."""
    body = np.array([0.1, -0.1, 0.5]) + np.asarray(hand[:3])
    seen_in = _check_marker(model, static, sim, body - np.array([0.0, 0.0, 0.2]), hand)
    assert "wrist" in seen_in, seen_in


def _check_marker(model, static, sim, xyz, hand):
    single, _, rgba = sim
    out = single(qpos_with(model, marker=xyz, hand=np.asarray(hand, np.float32)), rgba)
    seen_in = []
    for view in ("left", "right", "wrist"):
        pix, front = R.project(static, out["cam_xpos"], out["cam_xmat"], view, jnp.array([xyz]))
        r, c = np.round(np.asarray(pix[0])).astype(int)
        if not (bool(front[0]) and 0 <= r < H and 0 <= c < W):
            continue
        v = static.view_index(view)
        cam = np.asarray(out["cam_xpos"][static.cam_ids[v]])
        if out["depth"][v, r, c] < np.linalg.norm(cam - np.asarray(xyz)) - 0.05:
            continue  # covered by a nearer geom (e.g. a finger in the wrist view)
        rgb = np.asarray(out["rgb"][v, r, c])
        assert int(out["seg"][v, r, c]) == gid(model, "marker"), (view, r, c)
        assert rgb[0] > 50 and rgb[1] == 0 and rgb[2] == 0, (view, rgb)
        seen_in.append(view)
    return seen_in


def test_plane_depth_at_known_distance(static, sim, model):
    """The 'down' camera is 0.8 m straight above empty floor: depth = 0.8 / cos(ray angle)."""
    single, _, rgba = sim
    depth = np.asarray(single(qpos_with(model), rgba)["depth"][static.view_index("down")])
    f = (H / 2) / np.tan(np.deg2rad(45.0) / 2)
    rows, cols = np.meshgrid(np.arange(H), np.arange(W), indexing="ij")
    x, y = (cols + 0.5 - W / 2) / f, (H / 2 - rows - 0.5) / f
    np.testing.assert_allclose(depth, 0.8 * np.sqrt(1 + x**2 + y**2), rtol=1e-4)


def test_project_optical_axis_and_behind(static, sim, model):
    single, _, rgba = sim
    out = single(qpos_with(model), rgba)
    cid = static.cam_ids[static.view_index("left")]
    pos, mat = np.asarray(out["cam_xpos"][cid]), np.asarray(out["cam_xmat"][cid])
    pts = jnp.asarray(np.stack([pos - 1.0 * mat[:, 2], pos + 1.0 * mat[:, 2]]))  # ahead, behind
    pix, front = R.project(static, out["cam_xpos"], out["cam_xmat"], "left", pts)
    np.testing.assert_allclose(np.asarray(pix[0]), [(H - 1) / 2, (W - 1) / 2], atol=1e-4)
    assert np.asarray(front).tolist() == [True, False]


def test_moving_camera_follows_body(model, static, sim):
    """mjx.forward fills cam_xpos/cam_xmat of the wrist camera like mj_forward does."""
    single, _, rgba = sim
    hand = np.array([0.1, -0.05, -0.1, 0.6], np.float32)
    out = single(qpos_with(model, hand=hand), rgba)
    d = mujoco.MjData(model)
    d.qpos[:] = np.asarray(qpos_with(model, hand=hand))
    mujoco.mj_forward(model, d)
    np.testing.assert_allclose(np.asarray(out["cam_xpos"]), d.cam_xpos, atol=1e-5)
    np.testing.assert_allclose(np.asarray(out["cam_xmat"]).reshape(-1, 9), d.cam_xmat, atol=1e-5)
    other = single(qpos_with(model, hand=np.zeros(4, np.float32)), rgba)
    v = static.view_index("wrist")
    assert np.mean(np.asarray(out["rgb"][v]) != np.asarray(other["rgb"][v])) > 0.2


def test_hidden_geoms_never_drawn(model, sim):
    single, _, rgba = sim
    q = qpos_with(model, hand=np.zeros(4, np.float32))
    seg = np.asarray(single(q, rgba)["seg"])
    box = gid(model, "box")
    assert box in seg
    assert gid(model, "hidden_group3") not in seg and gid(model, "hidden_alpha0") not in seg
    hidden = single(q, rgba.at[box, 3].set(0.0))["seg"]  # runtime alpha 0 hides the geom
    assert box not in np.asarray(hidden)


def test_flat_lighting_gives_model_colours(model):
    """Without lights or checker every pixel shows exactly its geom's (material) colour."""
    cfg = R.RenderConfig(
        height=24, width=24, views=("left", "down"), ambient=1.0, light_intensity=0.0,
        fill_intensity=0.0, shadows=False, checker_contrast=0.0,
    )
    st_ = R.build_render_static(model, cfg)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    args = (
        data.geom_xpos, data.geom_xmat.reshape(-1, 3, 3), np.asarray(st_.geom_rgba, np.float32),
        data.cam_xpos, data.cam_xmat.reshape(-1, 3, 3),
    )
    rgb, seg = jax.jit(lambda *a: (R.render(st_, *a)[0], R.segmentation(st_, *a)))(*args)
    seg = np.asarray(seg)
    to8 = lambda c: np.round(np.asarray(c, np.float32) * np.float32(255)).astype(np.uint8)
    palette = to8(np.asarray(st_.geom_rgba)[:, :3])
    expect = np.where(seg[..., None] >= 0, palette[seg], to8(cfg.background))
    np.testing.assert_array_equal(np.asarray(rgb), expect.astype(np.uint8))
    floor = gid(model, "floor")
    np.testing.assert_array_equal(palette[floor], np.round(np.array([0.55, 0.5, 0.45]) * 255))
    assert len(np.unique(seg[0])) >= 7  # floor, background and most objects are seen


def test_matches_mujoco_segmentation(model, static, sim):
    """Per-pixel geom ids agree with MuJoCo's own OpenGL renderer (skipped without GL)."""
    try:
        renderer = mujoco.Renderer(model, H, W)
    except Exception as e:  # no EGL/OSMesa here
        pytest.skip(f"mujoco.Renderer unavailable: {e}")
    single, _, rgba = sim
    hand = np.array([0.05, -0.05, -0.1, 0.7], np.float32)
    q = qpos_with(model, marker=(0.1, 0.0, 0.25), hand=hand)
    seg = np.asarray(single(q, rgba)["seg"])
    d = mujoco.MjData(model)
    d.qpos[:] = np.asarray(q)
    mujoco.mj_forward(model, d)
    try:
        renderer.enable_segmentation_rendering()
        for v, name in enumerate(VIEWS):
            renderer.update_scene(d, name)
            ref = renderer.render()
            ref = np.where(ref[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), ref[..., 0], -1)
            assert np.mean(ref == seg[v]) > 0.99, name  # MuJoCo tessellates curved surfaces
    finally:
        renderer.close()


# ----------------------------------------------------------------------------- errors


def test_missing_camera_raises_naming_it(model):
    with pytest.raises(KeyError, match=r"'nope'.*available cameras.*'left'.*'wrist'"):
        R.build_render_static(model, R.RenderConfig(views=("left", "nope")))


def test_bad_inputs_raise_clear_errors(model, static):
    g, nc = model.ngeom, model.ncam
    good = dict(
        geom_xpos=jnp.zeros((g, 3)), geom_xmat=jnp.tile(jnp.eye(3), (g, 1, 1)),
        geom_rgba=jnp.ones((g, 4)), cam_xpos=jnp.zeros((nc, 3)),
        cam_xmat=jnp.tile(jnp.eye(3), (nc, 1, 1)),
    )
    with pytest.raises(ValueError, match=rf"geom_xpos: expected shape \({g}, 3\), got \({g + 1}, 3\)"):
        R.render(static, **{**good, "geom_xpos": jnp.zeros((g + 1, 3))})
    with pytest.raises(ValueError, match="cam_xmat: expected shape"):
        R.render(static, **{**good, "cam_xmat": jnp.zeros((nc, 9))})
    with pytest.raises(TypeError, match="geom_rgba: expected a float array"):
        R.render(static, **{**good, "geom_rgba": jnp.ones((g, 4), jnp.int32)})
    with pytest.raises(KeyError, match="'top' is not rendered"):
        R.project(static, good["cam_xpos"], good["cam_xmat"], "top", jnp.zeros((1, 3)))
    with pytest.raises(ValueError, match="RenderConfig.height"):
        R.RenderConfig(height=0)
    with pytest.raises(ValueError, match="RenderConfig.views"):
        R.RenderConfig(views=("left", "left"))
    with pytest.raises(ValueError, match="RenderConfig.light_dir"):
        R.RenderConfig(light_dir=(0.0, 0.0, 0.0))


# ----------------------------------------------------------------------------- video utilities


def _frames(t=6, h=10, w=14):
    rng = np.random.default_rng(0)
    return rng.integers(0, 256, (t, h, w, 3), dtype=np.uint8)


def test_tile_views_and_upscale():
    imgs = _frames(t=3)
    tiled = video.tile_views(imgs)
    assert tiled.shape == (10, 3 * 14, 3)
    for v in range(3):
        np.testing.assert_array_equal(tiled[:, v * 14 : (v + 1) * 14], imgs[v])
    stack = np.stack([imgs, imgs[::-1]])  # leading axes are kept: [T, V, h, w, 3]
    np.testing.assert_array_equal(video.tile_views(stack)[1], video.tile_views(imgs[::-1]))
    up = video.upscale(imgs[0], 3)
    assert up.shape == (30, 42, 3)
    np.testing.assert_array_equal(up[::3, ::3], imgs[0])
    np.testing.assert_array_equal(up[2::3, 1::3], imgs[0])
    with pytest.raises(TypeError, match="dtype uint8"):
        video.tile_views(imgs.astype(np.float32))
    with pytest.raises(ValueError, match="k: expected an int >= 1"):
        video.upscale(imgs[0], 0)


def test_write_png_round_trip(tmp_path):
    img = _frames(t=1)[0]
    path = video.write_png(tmp_path / "sub" / "a.png", img)
    np.testing.assert_array_equal(iio.imread(path), img)


@pytest.mark.skipif(not video.have_ffmpeg(), reason="imageio-ffmpeg not installed")
@pytest.mark.filterwarnings("ignore:os.fork:RuntimeWarning")  # ffmpeg subprocess, exec'd at once
def test_write_video_mp4_round_trip(tmp_path):
    frames = _frames(t=7, h=33, w=47)  # odd sizes are padded for the encoder
    path = video.write_video(tmp_path / "v.mp4", frames, fps=5)
    assert path.endswith(".mp4") and os.path.getsize(path) > 0
    read = [f for f in iio2.get_reader(path)]
    assert len(read) == 7 and read[0].shape == (34, 48, 3)


def test_write_video_gif_fallback(tmp_path, monkeypatch):
    frames = _frames(t=5)
    path = video.write_video(tmp_path / "v.gif", frames, fps=4)
    assert path.endswith(".gif")
    read = iio.imread(path, index=None)
    assert read.shape[:3] == (5, 10, 14)
    monkeypatch.setattr(video, "have_ffmpeg", lambda: False)
    path = video.write_video(tmp_path / "w.mp4", frames, fps=4)
    assert path == str(tmp_path / "w.gif") and iio.imread(path, index=None).shape[0] == 5


def test_label_draws_only_in_its_box():
    img = np.full((32, 48, 3), 128, np.uint8)
    out = video.label(img, "0.42", xy=(2, 2))
    changed = np.any(out != img, axis=-1)
    assert changed.sum() > 20
    rows, cols = np.nonzero(changed)
    assert rows.max() < 16 and cols.max() < 40  # a small box in the top-left corner
    assert np.any(np.all(out == 255, axis=-1)) and np.all(img == 128)  # white text; input untouched


def test_grid_layout_and_highlight():
    frames = _frames(t=5, h=8, w=6)
    g = video.grid(frames, ncols=3, highlight=4, border=2)
    assert g.shape == (2 * 12, 3 * 10, 3)
    np.testing.assert_array_equal(g[2:10, 12:18], frames[1])  # row 0, col 1
    np.testing.assert_array_equal(g[14:22, 12:18], frames[4])  # row 1, col 1
    np.testing.assert_array_equal(g[12, 10:20], np.tile([40, 220, 60], (10, 1)))  # highlighted edge
    np.testing.assert_array_equal(g[0, 0:10], np.tile([40, 40, 40], (10, 1)))  # normal edge
    assert np.all(g[12:, 20:] == 0)  # empty cell
    with pytest.raises(ValueError, match="highlight"):
        video.grid(frames, ncols=3, highlight=5)
