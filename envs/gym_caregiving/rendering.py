"""The caregiving scene's cameras (observation images, ``render()``, documentation shots) and the
markers that show the user's region to avoid and goal."""

from __future__ import annotations

import mujoco
import numpy as np

from .preferences import UserPreference

CAMERAS = {"scene": "scene", "wrist": "gen3/wrist"}


def show_user_markers(model: mujoco.MjModel, user: UserPreference) -> None:
    """Place and size the ``region_viz`` and ``goal_viz`` sites after ``user``'s region and goal (they are
    drawn only when a camera asks for site group 5)."""
    m = model
    sid, gid = m.site("region_viz").id, m.site("goal_viz").id
    r = user.region
    m.site_rgba[sid, 3] = 0.3 if r.active else 0.0
    a, b = np.asarray(r.a), np.asarray(r.b)
    if r.kind == "sphere":
        m.site_type[sid] = mujoco.mjtGeom.mjGEOM_SPHERE
        m.site_pos[sid], m.site_size[sid] = a, [r.radius, r.radius, r.radius]
        m.site_quat[sid] = [1, 0, 0, 0]
    elif r.kind == "capsule":
        axis = b - a
        half = float(np.linalg.norm(axis)) / 2
        m.site_type[sid] = mujoco.mjtGeom.mjGEOM_CAPSULE
        m.site_pos[sid], m.site_size[sid] = (a + b) / 2, [r.radius, half, 0]
        q = np.zeros(4)
        mujoco.mju_quatZ2Vec(q, axis / max(2 * half, 1e-9))
        m.site_quat[sid] = q
    elif r.kind == "box":
        m.site_type[sid] = mujoco.mjtGeom.mjGEOM_BOX
        m.site_pos[sid], m.site_size[sid] = a, b
        m.site_quat[sid] = [1, 0, 0, 0]
    g = user.goal
    m.site_rgba[gid, 3] = 0.3 if g is not None else 0.0
    if g is not None:
        gr = max(user.goal_radius, 0.015)
        m.site_pos[gid], m.site_size[gid] = g, [gr, gr, gr]


class SceneCameras:
    """Renders the scene and wrist cameras of one ``MjData``; the observation and visualisation renderers
    are made on first use and kept until ``close``."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, observation_size: tuple[int, int],
                 visualization_size: tuple[int, int]):
        self.model, self.data = model, data
        self.observation_width, self.observation_height = observation_size
        self.visualization_width, self.visualization_height = visualization_size
        self._obs_renderer: mujoco.Renderer | None = None
        self._vis_renderer: mujoco.Renderer | None = None

    def _get_obs_renderer(self) -> mujoco.Renderer:
        if self._obs_renderer is None:
            self._obs_renderer = mujoco.Renderer(self.model, self.observation_height, self.observation_width)
        return self._obs_renderer

    def _render_camera(self, camera: str, renderer: mujoco.Renderer, show_regions: bool = False) -> np.ndarray:
        if show_regions:
            opt = mujoco.MjvOption()
            opt.sitegroup[5] = 1
            renderer.update_scene(self.data, camera=camera, scene_option=opt)
        else:
            renderer.update_scene(self.data, camera=camera)
        return renderer.render().copy()

    def observation_images(self) -> dict[str, np.ndarray]:
        """The observation's ``pixels``: ``{"scene": HxWx3, "wrist": HxWx3}`` uint8."""
        return {
            "scene": self._render_camera("scene", self._get_obs_renderer()),
            "wrist": self._render_camera("gen3/wrist", self._get_obs_renderer()),
        }

    def render(self) -> np.ndarray:
        """The scene camera at the visualisation size."""
        if self._vis_renderer is None:
            self._vis_renderer = mujoco.Renderer(self.model, self.visualization_height, self.visualization_width)
        return self._render_camera("scene", self._vis_renderer)

    def render_camera(self, camera: str = "scene", width: int | None = None, height: int | None = None,
                      high_quality: bool = False, show_regions: bool = False) -> np.ndarray:
        """An image from ``"scene"`` or ``"wrist"`` at any size (docs, videos). ``high_quality`` turns on
        shadows and 4x multisampling, which the observation cameras leave off for speed;
        ``show_regions`` draws the user's region to avoid (red) and goal (green)."""
        name = CAMERAS.get(camera)
        if name is None:
            raise ValueError(f"Unknown camera {camera!r}; choose 'scene' or 'wrist'.")
        m = self.model
        saved = (m.vis.quality.offsamples, m.light_castshadow.copy())
        if high_quality:
            m.vis.quality.offsamples = 4
            m.light_castshadow[:] = 1
        r = mujoco.Renderer(m, height or self.visualization_height, width or self.visualization_width)
        try:
            return self._render_camera(name, r, show_regions)
        finally:
            r.close()
            m.vis.quality.offsamples, m.light_castshadow[:] = saved[0], saved[1]

    def close(self) -> None:
        for r in (self._obs_renderer, self._vis_renderer):
            if r is not None:
                r.close()
        self._obs_renderer = self._vis_renderer = None
