"""Headless rendering of a ``SynthScene`` with pyrender, in the OpenCV camera model.

The OpenCV <-> OpenGL conversion happens here, once, in two functions:

- :func:`gl_pose_from_cv`: pyrender's camera looks down its -z axis with y up, the
  OpenCV optical frame looks down +z with y down, so
  ``R_world_from_gl = R_world_from_cam @ diag(1, -1, -1)`` (flip y and z).
- :func:`gl_intrinsics_from_cv`: pyrender's ``IntrinsicsCamera`` projection maps a
  point to window coordinates ``x_w = fx X/Z + cx_gl`` and (after pyrender flips the
  read-back image to row 0 at the top) ``y_w = fy Y/Z + cy_gl``, measured from the
  top-left *corner* of the image; OpenGL samples pixel ``(c, r)`` at its centre
  ``(c + 0.5, r + 0.5)``. OpenCV puts pixel ``(c, r)``'s centre at ``u = c, v = r``
  (CONVENTIONS.md). Equating ``c + 0.5 = fx X/Z + cx_gl`` with ``c = fx X/Z + cx``
  gives ``cx_gl = cx + 0.5`` and likewise ``cy_gl = cy + 0.5``.
  ``tests/synth/test_render.py`` projects scene points and finds them on the
  rendered pixels, and shows that dropping the shift moves them by 0.5 px.

Known traps handled: ``PYOPENGL_PLATFORM`` and ``np.infty`` (``synth/_gl.py``);
pyrender renders from the first camera ever added to a scene unless told otherwise,
so the renderer owns exactly one camera node, sets it as the scene's main camera and
moves it per view.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.scene.cameras import CameraIntrinsics
from synth._gl import import_pyrender
from synth.layout import CameraPose, RenderOptions
from synth.scene import SynthScene

__all__ = [
    "GL_FROM_CV",
    "RenderStats",
    "Renderer",
    "degrade_image",
    "gl_intrinsics_from_cv",
    "gl_pose_from_cv",
    "project_points",
]

logger = logging.getLogger(__name__)

#: Spacing of the scene-node origins (see ``Renderer.__init__``), metres.
_NODE_ORIGIN_STEP_M = 0.01

#: Optical (OpenCV: x right, y down, z forward) to OpenGL camera (x right, y up, z back).
GL_FROM_CV = np.diag([1.0, -1.0, -1.0])


def gl_pose_from_cv(R_world_from_cam: np.ndarray, position_m: np.ndarray) -> np.ndarray:
    """4x4 pose of the pyrender camera node (world from GL camera), from an OpenCV pose.

    Examples
    --------
    >>> from pipeline.geometry.gravity import C0_LEVEL_FROM_OPTICAL
    >>> T = gl_pose_from_cv(C0_LEVEL_FROM_OPTICAL, np.zeros(3))
    >>> (0.0 - T[:3, 2]).tolist()  # the GL camera looks down its -z: along world +x here
    [1.0, 0.0, 0.0]
    """
    T = np.eye(4)
    T[:3, :3] = np.asarray(R_world_from_cam, dtype=np.float64) @ GL_FROM_CV
    T[:3, 3] = np.asarray(position_m, dtype=np.float64).reshape(3)
    return T


def gl_intrinsics_from_cv(k: CameraIntrinsics) -> tuple[float, float, float, float]:
    """``(fx, fy, cx_gl, cy_gl)`` for pyrender's ``IntrinsicsCamera``: the half-pixel shift.

    Examples
    --------
    >>> gl_intrinsics_from_cv(CameraIntrinsics(500.0, 500.0, 319.5, 239.5, 640, 480))
    (500.0, 500.0, 320.0, 240.0)
    """
    return (float(k.fx), float(k.fy), float(k.cx) + 0.5, float(k.cy) + 0.5)


def project_points(
    points_world_m: np.ndarray,
    R_world_from_cam: np.ndarray,
    position_m: np.ndarray,
    k: CameraIntrinsics,
) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV pinhole projection of world points (no distortion).

    Parameters
    ----------
    points_world_m : (N, 3)
    R_world_from_cam : (3, 3)
    position_m : (3,)
    k : CameraIntrinsics

    Returns
    -------
    uv_px : (N, 2) float64
        ``u = fx x/z + cx``, ``v = fy y/z + cy`` (NaN where ``z <= 0``).
    z_m : (N,) float64
        Depth along the optical axis.
    """
    p = np.asarray(points_world_m, dtype=np.float64).reshape(-1, 3)
    pc = (p - np.asarray(position_m).reshape(1, 3)) @ np.asarray(R_world_from_cam)
    z = pc[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.where(z > 0, k.fx * pc[:, 0] / z + k.cx, np.nan)
        v = np.where(z > 0, k.fy * pc[:, 1] / z + k.cy, np.nan)
    return np.stack([u, v], 1), z


@dataclass(frozen=True)
class RenderStats:
    """Timing of a renderer: the first frame (texture upload) and the rest."""

    setup_s: float
    first_frame_s: float
    frames: int
    frames_s: float

    @property
    def fps(self) -> float:
        """Frames per second after the first frame."""
        n = self.frames - 1
        return n / self.frames_s if n > 0 and self.frames_s > 0 else float("nan")


_TEXTURE_CLASS = None


def _texture_class(pr):
    """A pyrender ``Texture`` that also sets anisotropic filtering when uploaded.

    pyrender sets trilinear mipmapping only, so ground seen at grazing angles blurs
    to nothing (a known trap). ``GL_TEXTURE_MAX_ANISOTROPY`` (core in GL 4.6, the
    ``EXT_texture_filter_anisotropic`` extension before) keeps it sharp along the
    viewing direction. Where the driver lacks it, the call fails harmlessly.
    """
    global _TEXTURE_CLASS
    if _TEXTURE_CLASS is None:
        from OpenGL import GL

        class AnisotropicTexture(pr.Texture):
            max_anisotropy = 1.0

            def _add_to_context(self):
                super()._add_to_context()
                if self.max_anisotropy > 1.0:
                    try:
                        GL.glBindTexture(self.tex_type, self._texid)
                        GL.glTexParameterf(self.tex_type, 0x84FE, self.max_anisotropy)
                        GL.glBindTexture(self.tex_type, 0)
                    except GL.GLError:  # driver without anisotropic filtering
                        logger.warning("anisotropic filtering unavailable")

        _TEXTURE_CLASS = AnisotropicTexture
    return _TEXTURE_CLASS


class Renderer:
    """One pyrender offscreen renderer and scene, reused for every camera.

    Parameters
    ----------
    scene : SynthScene
    options : RenderOptions
    width, height : int
        Initial viewport; :meth:`render` resizes it when a camera's image differs.

    Notes
    -----
    Use as a context manager, or call :meth:`close`: the GL context is freed there.
    """

    def __init__(
        self, scene: SynthScene, options: RenderOptions, width: int = 640, height: int = 480
    ):
        t0 = time.perf_counter()
        self._pr = pr = import_pyrender()
        self.options = options
        opts = scene.options
        self._scene = pr.Scene(bg_color=[*opts.sky_rgb, 1.0], ambient_light=[opts.ambient] * 3)
        shade_of = None
        if opts.shading == "baked":
            sun = scene.sun_direction()

            def shade_of(normals):
                return baked_shade(normals, sun, opts.ambient, opts.sun_intensity)

        # pyrender draws opaque nodes sorted by the distance of their origin to the camera,
        # ties in the order of a set (memory addresses): where two surfaces meet (an
        # object on the ground) a pixel could then change from run to run. Each node
        # gets its own origin, _NODE_ORIGIN_STEP_M apart below the ground (the vertices
        # are stored relative to it), so the order is fixed and images byte-identical.
        for i, tm in enumerate(scene.meshes):
            origin = np.array([0.0, 0.0, -_NODE_ORIGIN_STEP_M * (i + 1)])
            pose = np.eye(4)
            pose[:3, 3] = origin
            self._scene.add(self._pyrender_mesh(tm, shade_of, origin), name=tm.name, pose=pose)
        if opts.shading == "lit" and opts.sun_intensity > 0:
            sun = pr.DirectionalLight(color=np.ones(3), intensity=opts.sun_intensity)
            self._scene.add(sun, pose=self._light_pose(scene.sun_direction()))
        self._flags = pr.RenderFlags.NONE if opts.shading == "lit" else pr.RenderFlags.FLAT
        cam = pr.IntrinsicsCamera(1.0, 1.0, 0.0, 0.0, znear=options.znear_m, zfar=options.zfar_m)
        self._camera_node = self._scene.add(cam, pose=np.eye(4), name="camnet_camera")
        self._scene.main_camera_node = self._camera_node
        self._renderer = pr.OffscreenRenderer(int(width), int(height))
        self._frames = 0
        self._first_s = 0.0
        self._rest_s = 0.0
        self._setup_s = time.perf_counter() - t0

    def _pyrender_mesh(self, tm, shade_of=None, origin=None):
        pr = self._pr
        mesh = tm.mesh
        normals = np.asarray(mesh.vertex_normals, dtype=np.float32)
        # Flat-shaded prisms: vertices are not shared between faces, so these are exact.
        sampler = pr.Sampler(
            magFilter=pr.GLTF.LINEAR,
            minFilter=pr.GLTF.LINEAR_MIPMAP_LINEAR,
            wrapS=pr.GLTF.CLAMP_TO_EDGE,
            wrapT=pr.GLTF.CLAMP_TO_EDGE,
        )
        source, channels = tm.texture, "RGB"
        if (source.shape[1] * 3) % 4:
            # GL_UNPACK_ALIGNMENT is 4: RGB rows of other lengths would upload sheared.
            source = np.dstack([source, np.full(source.shape[:2], 255, np.uint8)])
            channels = "RGBA"
        texture = _texture_class(pr)(source=source, source_channels=channels, sampler=sampler)
        texture.max_anisotropy = float(self.options.max_anisotropy)
        material = pr.MetallicRoughnessMaterial(
            baseColorTexture=texture,
            metallicFactor=0.0,
            roughnessFactor=1.0,
            alphaMode="OPAQUE",
        )
        colors = None
        if shade_of is not None:
            shade = shade_of(normals.astype(np.float64)).astype(np.float32)
            colors = np.repeat(shade[:, None], 4, axis=1)
            colors[:, 3] = 1.0
        prim = pr.Primitive(
            positions=np.asarray(mesh.vertices - (0.0 if origin is None else origin), np.float32),
            normals=normals,
            color_0=colors,
            texcoord_0=np.asarray(tm.uv, dtype=np.float32),
            indices=np.asarray(mesh.faces, dtype=np.uint32),
            material=material,
        )
        return pr.Mesh(primitives=[prim], name=tm.name)

    @staticmethod
    def _light_pose(towards_sun: np.ndarray) -> np.ndarray:
        """A directional light shines along its node's -z: put +z towards the sun."""
        z = towards_sun / np.linalg.norm(towards_sun)
        x = np.cross([0.0, 0.0, 1.0], z)
        x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0.0, 0.0])
        y = np.cross(z, x)
        T = np.eye(4)
        T[:3, :3] = np.stack([x, y, z], 1)
        return T

    def render(self, camera: CameraPose) -> tuple[np.ndarray, np.ndarray]:
        """Render one camera.

        Returns
        -------
        color : (H, W, 3) uint8
            RGB, row 0 at the top, pixel ``(c, r)`` centred at OpenCV ``(u, v) = (c, r)``.
        depth_m : (H, W) float32
            Depth along the optical axis (OpenCV z), metres; 0 where nothing was hit.
        """
        return self.render_pose(camera.R_world_from_cam, camera.position_m, camera.intrinsics)

    def render_pose(self, R_world_from_cam, position_m, k: CameraIntrinsics):
        """Render from an explicit OpenCV pose and intrinsics (see :meth:`render`)."""
        t0 = time.perf_counter()
        fx, fy, cx, cy = gl_intrinsics_from_cv(k)
        cam = self._camera_node.camera
        cam.fx, cam.fy, cam.cx, cam.cy = fx, fy, cx, cy
        self._scene.set_pose(self._camera_node, gl_pose_from_cv(R_world_from_cam, position_m))
        if self._scene.main_camera_node is not self._camera_node:  # never the wrong camera
            self._scene.main_camera_node = self._camera_node
        r = self._renderer
        if (r.viewport_width, r.viewport_height) != (k.width, k.height):
            r.viewport_width, r.viewport_height = int(k.width), int(k.height)
        color, depth = r.render(self._scene, flags=self._flags)
        dt = time.perf_counter() - t0
        if self._frames == 0:
            self._first_s = dt
        else:
            self._rest_s += dt
        self._frames += 1
        return np.ascontiguousarray(color[:, :, :3]), depth

    def set_visible(self, mesh_name: str, visible: bool) -> None:
        """Show or hide the scene mesh called ``mesh_name`` (a ``TexturedMesh`` name).

        Raises
        ------
        KeyError
            No mesh of that name (the message lists the names).
        """
        nodes = [n for n in self._scene.mesh_nodes if n.name == mesh_name]
        if not nodes:
            names = sorted(n.name for n in self._scene.mesh_nodes)
            raise KeyError(f"no mesh {mesh_name!r}; meshes: {', '.join(names)}")
        for n in nodes:
            n.mesh.is_visible = bool(visible)

    @property
    def stats(self) -> RenderStats:
        """Set-up, first-frame and per-frame timing so far."""
        return RenderStats(self._setup_s, self._first_s, self._frames, self._rest_s)

    def close(self) -> None:
        """Free the GL context (idempotent)."""
        if self._renderer is not None:
            self._renderer.delete()
            self._renderer = None

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def baked_shade(normals, towards_sun, ambient: float, sun_intensity: float) -> np.ndarray:
    """Lambert shading of a directional light plus ambient: ``ambient + E cos(a) / pi``.

    Parameters
    ----------
    normals : (V, 3) unit normals, world frame.
    towards_sun : (3,) unit vector towards the sun.
    ambient, sun_intensity : float

    Returns
    -------
    (V,) float64 in [0, 1]: the factor multiplying the texture colour.

    Examples
    --------
    >>> baked_shade(np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), np.array([0, 0, 1.0]),
    ...             0.35, np.pi * 0.5).tolist()
    [0.85, 0.35]
    """
    cos = np.clip(np.asarray(normals) @ np.asarray(towards_sun), 0.0, None)
    return np.clip(ambient + sun_intensity * cos / np.pi, 0.0, 1.0)


def degrade_image(image: np.ndarray, options: RenderOptions, rng: np.random.Generator):
    """Blur, then add Gaussian noise (grey levels), as ``RenderOptions`` say. uint8 out.

    JPEG compression (``image_format: jpeg``) happens when the file is written.
    """
    out = image
    if options.blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), options.blur_sigma_px)
    if options.noise_sigma_grey > 0:
        noisy = out.astype(np.float32) + rng.normal(
            0.0, options.noise_sigma_grey, out.shape
        ).astype(np.float32)
        out = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return out
