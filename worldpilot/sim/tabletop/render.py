"""Cameras and fast offscreen rendering for the tabletop.

The agentview camera is a free camera orbiting a pivot above the table (lookat, distance, azimuth, elevation),
which is how the camera axis perturbs it; the wrist camera is fixed to the hand in the MJCF. Rendering turns
off shadows, reflections, skybox and friends after every `update_scene`: at 64 x 64 they cost more than the
geometry.
"""

from __future__ import annotations

import atexit
import threading
import weakref
from dataclasses import dataclass, replace

import mujoco
import numpy as np

from worldpilot.sim.tabletop import scene as S

_OFF_FLAGS = (
    mujoco.mjtRndFlag.mjRND_SHADOW,
    mujoco.mjtRndFlag.mjRND_REFLECTION,
    mujoco.mjtRndFlag.mjRND_SKYBOX,
    mujoco.mjtRndFlag.mjRND_FOG,
    mujoco.mjtRndFlag.mjRND_HAZE,
    mujoco.mjtRndFlag.mjRND_ADDITIVE,
)


@dataclass(frozen=True)
class CameraPose:
    """Orbit camera: looks at `lookat` from `distance` m; azimuth/elevation in degrees (MuJoCo convention)."""

    lookat: tuple[float, float, float]
    distance: float
    azimuth: float
    elevation: float

    def position(self) -> np.ndarray:
        return np.asarray(self.lookat) - self.distance * _forward(self.azimuth, self.elevation)

    def look_offset(self, d_azimuth: float, d_elevation: float) -> CameraPose:
        """Turn the view direction by the given degrees while the camera stays where it is."""
        pos = self.position()
        az, el = self.azimuth + d_azimuth, self.elevation + d_elevation
        lookat = pos + self.distance * _forward(az, el)
        return CameraPose(tuple(float(v) for v in lookat), self.distance, az, el)

    def orbit(self, d_azimuth: float = 0.0, d_elevation: float = 0.0, distance_scale: float = 1.0) -> CameraPose:
        """Move the camera about the pivot (the lookat point)."""
        el = float(np.clip(self.elevation + d_elevation, -89.0, -5.0))
        return replace(self, azimuth=self.azimuth + d_azimuth, elevation=el, distance=self.distance * distance_scale)


def _forward(azimuth: float, elevation: float) -> np.ndarray:
    a, e = np.deg2rad(azimuth), np.deg2rad(elevation)
    return np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


# Behind the robot, looking over the gripper at the table: image left = robot left (+y).
AGENTVIEW = CameraPose(lookat=(0.05, 0.0, 0.0), distance=0.70, azimuth=0.0, elevation=-55.0)


_LIVE: weakref.WeakSet = weakref.WeakSet()  # renderers not closed yet
_HOOKED: list[bool] = []


def _close_live() -> None:
    """Close what is still open before the GL display goes: a renderer that the garbage collector frees at
    interpreter exit finds the EGL display terminated and prints a traceback per renderer (mujoco 3.3). Registered
    after the first `mujoco.Renderer` exists, i.e. after mujoco's own exit hook, so that it runs before it."""
    for r in list(_LIVE):
        try:
            r.close()
        except Exception:  # noqa: BLE001 - at exit only: another library (robosuite's renderer) ended the display first
            pass
    for key, ctx in list(_SHARED_GL.items()):
        _SHARED_GL.pop(key, None)
        try:
            ctx.free()
        except Exception:  # noqa: BLE001 - as above
            pass


_SHARED_GL: dict[int, object] = {}  # thread id -> the GL context every renderer of that thread draws in


def _shared_gl_context():
    """This thread's GL context, made once. A renderer's first MuJoCo render context in a fresh GL context costs
    ~50 ms (the software rasterizer sets itself up per GL context); in a context that already holds one, ~2 ms. An
    eval worker builds an env per (task, slot), so the renderers of a thread share one GL context."""
    from mujoco import gl_context

    key = threading.get_ident()
    ctx = _SHARED_GL.get(key)
    if ctx is None and gl_context.GLContext is not None:
        ctx = _SHARED_GL[key] = gl_context.GLContext(64, 64)  # draws go to each renderer's offscreen buffer
    return ctx


class SharedContextRenderer(mujoco.Renderer):
    """`mujoco.Renderer` drawing in its thread's shared GL context (`_shared_gl_context`) into its own MuJoCo render
    context (offscreen buffer, the model's textures and meshes); selects that buffer before each render, since
    several renderers now take turns in one GL context. The same pixels as a renderer with a context of its own
    (tests/test_sim_env.py)."""

    def __init__(self, model: mujoco.MjModel, height: int, width: int, max_geom: int = 10000):
        from mujoco import _render

        if width > model.vis.global_.offwidth or height > model.vis.global_.offheight:
            raise ValueError(f"SharedContextRenderer: {width} x {height} exceeds the model's offscreen buffer "
                             f"{model.vis.global_.offwidth} x {model.vis.global_.offheight}")
        # mujoco.Renderer's own fields (mujoco 3.3, pinned), its GL context the shared one
        self._width, self._height, self._model = width, height, model
        self._scene = mujoco.MjvScene(model=model, maxgeom=max_geom)
        self._scene_option = mujoco.MjvOption()
        self._rect = _render.MjrRect(0, 0, width, height)
        self._gl_context = _shared_gl_context()
        if self._gl_context:
            self._gl_context.make_current()
        self._mjr_context = _render.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_150.value)
        _render.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr_context)
        self._mjr_context.readDepthMap = mujoco.mjtDepthMap.mjDEPTH_ZEROFAR
        self._depth_rendering = self._segmentation_rendering = False

    def render(self, *, out: np.ndarray | None = None) -> np.ndarray:
        from mujoco import _render

        if self._mjr_context is None:
            raise RuntimeError("render cannot be called after close.")
        if self._gl_context:
            self._gl_context.make_current()
        _render.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN.value, self._mjr_context)
        return super().render(out=out)

    def close(self) -> None:
        """Free this renderer's MuJoCo render context; the shared GL context stays for the thread's others."""
        if getattr(self, "_mjr_context", None) is not None:
            if self._gl_context:
                self._gl_context.make_current()
            self._mjr_context.free()
        self._mjr_context = None
        self._gl_context = None


class FastRenderer:
    """A `mujoco.Renderer` with the expensive scene flags switched off; renders one camera at a time."""

    def __init__(self, model: mujoco.MjModel, size: int):
        self.model = model
        # GL buffers sized for what is drawn: the model's offscreen buffer (Metaworld's asks 640 x 480) and its
        # shadow map (4096^2 by default; shadows are off here) otherwise cost ~150 MB per renderer in llvmpipe.
        # Same pixels (tests/test_metaworld.py, tests/test_sim_env.py)
        model.vis.global_.offwidth = model.vis.global_.offheight = size
        model.vis.quality.shadowsize = 0
        self.renderer = SharedContextRenderer(model, size, size)
        _LIVE.add(self)
        if not _HOOKED:
            atexit.register(_close_live)
            _HOOKED.append(True)
        self.free_cam = mujoco.MjvCamera()
        self.free_cam.type = mujoco.mjtCamera.mjCAMERA_FREE
        self.option = mujoco.MjvOption()
        self.option.geomgroup[S.HIDDEN_GROUP] = 0
        self.camera_options: dict[int, mujoco.MjvOption] = {}  # model camera id -> its own option (`skip_group`)

    def skip_group(self, camera: int, group: int) -> None:
        """Draw `camera` without the geoms of `group` (which every other view draws): geometry the camera never
        sees (e.g. the arm behind a gripper camera) still costs its triangles in a software renderer."""
        opt = self.camera_options.setdefault(camera, mujoco.MjvOption())
        opt.geomgroup[:] = self.option.geomgroup
        opt.geomgroup[group] = 0

    def set_pose(self, pose: CameraPose) -> None:
        self.free_cam.lookat[:] = pose.lookat
        self.free_cam.distance = pose.distance
        self.free_cam.azimuth = pose.azimuth
        self.free_cam.elevation = pose.elevation

    def render(self, data: mujoco.MjData, camera: int | None = None) -> np.ndarray:
        """Agentview (the free camera) when `camera` is None, else the model camera with that id."""
        option = self.option if camera is None else self.camera_options.get(camera, self.option)
        self.renderer.update_scene(data, camera=self.free_cam if camera is None else camera, scene_option=option)
        flags = self.renderer.scene.flags
        for f in _OFF_FLAGS:
            flags[f] = 0
        return self.renderer.render()

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        if self in _LIVE:
            _LIVE.discard(self)
            self.renderer.close()


class RenderedEnv:
    """What the suites' gym envs share: a `FastRenderer` in `_renderer`, the sim state in `data`, the perturbation
    the next `reset` applies, and `step` over the env's `_advance`, `_obs`, `_info`, `_t` and `max_steps`. Put it
    before `gym.Env` among the bases."""

    _renderer: FastRenderer | None
    perturbation = None
    # "visual": the broad visual randomization of the WAM's corpus (camera, light, background); the tabletop also
    # has "appearance": the same light and background draws with the camera left where it is
    randomize_modes: tuple[str, ...] = ("visual",)

    def check_randomize(self, randomize: str | None) -> str | None:
        """`randomize` (None or one of `randomize_modes`), else a ValueError naming them."""
        if randomize is not None and randomize not in self.randomize_modes:
            raise ValueError(f"randomize: expected None or one of {list(self.randomize_modes)} for "
                             f"{type(self).__name__}, found {randomize!r}")
        return randomize

    def step(self, action, render: bool = True):
        """gym's step: `_advance` (one control step, -> success), then the observation; success terminates.

        `render=False` (evaluation, on a step after which the policy is not asked): the observation holds the state
        and the instruction but no images, which are most of a step's cost. Frames drawn with image noise are
        rendered anyway: their noise stream advances once per frame, so a skipped frame would change the next."""
        success = self._advance(action)
        truncated = self._t >= self.max_steps and not success
        obs = self._obs() if render or self.frames_draw_noise else {"state": self._state(),
                                                                     "instruction": self.instruction}
        return obs, float(success), success, truncated, self._info(success)

    @property
    def frames_draw_noise(self) -> bool:
        """Whether each rendered frame draws from the episode's noise stream (the noise axis; an env with noise of
        its own extends this)."""
        p = self.perturbation
        return p is not None and getattr(p, "axis", None) == "noise"

    def set_perturbation(self, perturbation) -> None:
        """Use `perturbation` (a `Perturbation`, or None) from the next `reset` on; level 0 means none."""
        if perturbation is not None and not perturbation.active:
            perturbation = None
        self.perturbation = perturbation

    def render(self) -> np.ndarray:
        return self._renderer.render(self.data)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
