"""Fast headless camera rendering for LIBERO scenes, leaving the physics model untouched.

The stock scene (libero_goal: 565k mesh vertices, 4096² textures, reflections, 4× MSAA, a
640×480 offscreen buffer) costs ~0.1–0.3 s per camera frame on Mesa llvmpipe. The 'fast'
profile renders a *separate* copy of the scene — visual meshes simplified by vertex
clustering, textures downsampled, no reflections, no MSAA, an offscreen buffer of the image
size — and poses it every frame from the physics data's body frames. The simulated model
and data are only read, so the trajectory cannot change; the copy is compiled once per
scene and cached as an MJB file.

Where a fast frame's time goes (perf + A/B toggles, libero_goal, both 128² cameras, Mesa
llvmpipe, 2 shared cores): ~80% on the calling thread — llvmpipe's vertex transform, lighting
and triangle setup for every submitted geom — and ~20% in its rasteriser threads; Python
(_sync, mjv_updateScene, the observables) and mjr_readPixels are < 0.5 ms. Of the old
profile (45k faces, ~14 ms CPU under load): mesh triangles ~40%, textured primitives
(walls, table, legs; cylinders tessellated 28×16) ~25%, the skybox ~5% although walls hide
it, fixed per-frame work ~15%. No light casts shadows here, so there is no depth pass.
Hence the defaults: a 5 mm floor on the clustering cell plus 600 faces per mesh (18k faces),
no skybox, 12×6 primitives, and frustum culling per camera (pixel-identical); together
~0.6× the CPU time of the old profile for +0.4 MAE. Resolution and texture size matter
little (32 px still costs ~60% of 128 px). LP_NUM_THREADS made no consistent difference.

Images come out exactly as robosuite's stock camera observations do: (H, W, 3) uint8 in
OpenGL row order (upside down; ``img[::-1]`` is upright), rendered at the instant the
robosuite observables sample.
"""
from __future__ import annotations

import hashlib
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from actvla.sim import headless  # noqa: F401  (MUJOCO_GL before mujoco is imported)

import mujoco  # noqa: E402

RENDER_PROFILES = ("fast", "stock")
_CULLED_GROUP = 5  # geom group that hides frustum-culled geoms
_CACHE_FORMAT = 4  # bump when the render-model recipe changes, to invalidate old cache files


@dataclass(frozen=True)
class FastRenderSettings:
    """What the 'fast' profile trades for speed; part of the cache key."""

    max_faces_per_mesh: int = 600
    min_cell_m: float = 0.005  # never cluster finer than 5 mm: detail below a pixel costs triangles, not looks
    max_texture_size: int = 256
    msaa_samples: int = 0
    reflections: bool = False
    skybox: bool = False  # hidden behind LIBERO's walls, yet drawn first over the whole viewport
    frustum_cull: bool = True  # skip geoms whose bounding sphere is outside a camera's view (lossless)
    primitive_slices: int = 12  # cylinder/sphere tessellation (MuJoCo's default 28 x 16)
    primitive_stacks: int = 6


def check_profile(profile: str) -> str:
    if profile not in RENDER_PROFILES:
        raise ValueError(f"unknown render profile {profile!r}: use one of {', '.join(RENDER_PROFILES)}")
    return profile


def render_cache_dir() -> Path:
    """Where simplified render models live: $ACTVLA_RENDER_CACHE, else ~/.cache/actvla/render."""
    env = os.environ.get("ACTVLA_RENDER_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "actvla" / "render"


# -- mesh simplification --------------------------------------------------------------
@dataclass
class MeshData:
    """One triangle mesh with per-face-corner texture coordinates (MuJoCo's layout)."""

    vert: np.ndarray  # (n, 3) float
    face: np.ndarray  # (f, 3) int, into vert
    texcoord: np.ndarray  # (t, 2) float, may be empty
    facetex: np.ndarray  # (f, 3) int into texcoord, or empty when texcoord is


def simplify_mesh(mesh: MeshData, max_faces: int, min_cell: float = 0.0) -> MeshData:
    """Vertex clustering on a uniform grid: the finest grid that keeps ≤ max_faces faces and has
    cells of at least min_cell (so small parts far below a pixel get few faces).

    On textured meshes a face corner is clustered by position *and* texture coordinate, so
    corners of different texture-atlas charts never merge and textures keep their place
    (at the price of hairline cracks along seams, invisible at camera resolution).
    """
    lo = mesh.vert.min(axis=0)
    extent = float((mesh.vert.max(axis=0) - lo).max()) or 1.0
    finest = 1024 if min_cell <= 0 else max(1, min(1024, int(extent / min_cell)))
    if len(mesh.face) <= max_faces and finest == 1024:
        return mesh
    best, low_res, high_res = None, 1, finest
    while low_res <= high_res:  # binary search: the finest grid within the face budget
        res = (low_res + high_res) // 2
        candidate = _cluster(mesh, lo, extent / res, res)
        if len(candidate.face) <= max_faces:
            best, low_res = (res, candidate), res + 1
        else:
            high_res = res - 1
    res, best = best if best is not None else (1, None)
    while best is None or len(best.vert) < 4 or len(best.face) < 1:  # MuJoCo needs 4 vertices: refine
        res += 1
        if res > 1024:
            return mesh
        best = _cluster(mesh, lo, extent / res, res)
    return best if len(best.face) < len(mesh.face) else mesh


def _cluster(mesh: MeshData, lo: np.ndarray, cell: float, uv_res: int) -> MeshData:
    corner_vert = mesh.face.reshape(-1)
    key = np.floor((mesh.vert[corner_vert] - lo) / cell).astype(np.int64)
    textured = len(mesh.texcoord) > 0
    if textured:
        corner_tex = mesh.facetex.reshape(-1)
        key = np.concatenate([key, np.floor(mesh.texcoord[corner_tex] * uv_res).astype(np.int64)], axis=1)
    _, cluster = np.unique(key, axis=0, return_inverse=True)
    cluster = cluster.reshape(-1)
    n = int(cluster.max()) + 1
    counts = np.bincount(cluster, minlength=n).astype(np.float64)[:, None]
    vert = _cluster_mean(cluster, mesh.vert[corner_vert], n) / counts
    face = cluster.reshape(-1, 3)
    keep = (face[:, 0] != face[:, 1]) & (face[:, 1] != face[:, 2]) & (face[:, 0] != face[:, 2])
    face = face[keep]
    # drop duplicates (same corners, same orientation): rotate each triangle to start at its smallest index
    shift = np.argmin(face, axis=1)
    canon = np.take_along_axis(face, (np.arange(3)[None, :] + shift[:, None]) % 3, axis=1)
    _, first = np.unique(canon, axis=0, return_index=True)
    face = face[np.sort(first)]
    used, face = np.unique(face, return_inverse=True)
    face = face.reshape(-1, 3)
    if not textured:
        return MeshData(vert[used], face, mesh.texcoord, mesh.facetex)
    texcoord = _cluster_mean(cluster, mesh.texcoord[corner_tex], n) / counts
    return MeshData(vert[used], face, texcoord[used], face.copy())


def _cluster_mean(cluster: np.ndarray, values: np.ndarray, n: int) -> np.ndarray:
    return np.stack([np.bincount(cluster, values[:, k], minlength=n) for k in range(values.shape[1])], axis=1)


def compiled_mesh(model: mujoco.MjModel, i: int) -> MeshData:
    """Mesh i of a compiled model, moved back from MuJoCo's inertial frame to the (scaled) asset frame."""
    v0, nv = model.mesh_vertadr[i], model.mesh_vertnum[i]
    f0, nf = model.mesh_faceadr[i], model.mesh_facenum[i]
    t0, nt = model.mesh_texcoordadr[i], model.mesh_texcoordnum[i]
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, model.mesh_quat[i])
    vert = model.mesh_vert[v0 : v0 + nv].astype(np.float64) @ rot.reshape(3, 3).T + model.mesh_pos[i]
    face = model.mesh_face[f0 : f0 + nf].astype(np.int64)
    if t0 >= 0 and nt > 0:
        texcoord = model.mesh_texcoord[t0 : t0 + nt].astype(np.float64)
        facetex = model.mesh_facetexcoord[f0 : f0 + nf].astype(np.int64)
    else:
        texcoord, facetex = np.zeros((0, 2)), np.zeros((0, 3), dtype=np.int64)
    return MeshData(vert, face, texcoord, facetex)


# -- the render model -----------------------------------------------------------------
def render_model(physics_model: mujoco.MjModel, xml: str, settings: FastRenderSettings) -> mujoco.MjModel:
    """The simplified copy of a scene, from the cache or built (and cached) now."""
    key = hashlib.sha256(repr((_CACHE_FORMAT, asdict(settings), xml)).encode()).hexdigest()[:24]
    path = render_cache_dir() / f"scene-{key}.mjb"
    if not path.exists():
        model = _build_render_model(physics_model, xml, settings, path.parent)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".tmp{os.getpid()}")
        mujoco.mj_saveModel(model, str(tmp), None)
        os.replace(tmp, path)
    model = mujoco.MjModel.from_binary_path(str(path))
    if model.ngeom != physics_model.ngeom or model.nbody != physics_model.nbody:
        raise RuntimeError(f"render model {path} does not match the scene (delete it and retry)")
    return model


def _build_render_model(physics_model, xml: str, settings: FastRenderSettings, cache: Path) -> mujoco.MjModel:
    spec = mujoco.MjSpec.from_string(xml)
    if len(spec.meshes) != physics_model.nmesh:
        raise RuntimeError("scene XML and physics model disagree on the meshes; cannot build a render model")
    for i, mesh_spec in enumerate(spec.meshes):
        simple = simplify_mesh(compiled_mesh(physics_model, i), settings.max_faces_per_mesh, settings.min_cell_m)
        mesh_spec.file = ""
        mesh_spec.scale = [1.0, 1.0, 1.0]
        mesh_spec.refpos = [0.0, 0.0, 0.0]
        mesh_spec.refquat = [1.0, 0.0, 0.0, 0.0]
        mesh_spec.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL  # robust for thin simplified shells
        mesh_spec.uservert = simple.vert.astype(np.float32).reshape(-1).tolist()
        mesh_spec.userface = simple.face.astype(np.int32).reshape(-1).tolist()
        mesh_spec.usernormal = []
        mesh_spec.userfacenormal = []
        mesh_spec.usertexcoord = simple.texcoord.astype(np.float32).reshape(-1).tolist()
        mesh_spec.userfacetexcoord = simple.facetex.astype(np.int32).reshape(-1).tolist()
    for i, tex in enumerate(spec.textures):
        if tex.file:
            tex.file = str(_downsampled_texture(Path(tex.file), settings.max_texture_size, cache / "textures"))
            tex.colorspace = mujoco.mjtColorSpace(int(physics_model.tex_colorspace[i]))  # as the stock compile decided
    return spec.compile()


def _downsampled_texture(src: Path, max_size: int, cache: Path) -> Path:
    from PIL import Image

    stat = src.stat()
    key = hashlib.sha256(f"{src.resolve()}|{stat.st_size}|{stat.st_mtime_ns}|{max_size}".encode()).hexdigest()[:20]
    out = cache / f"{src.stem}-{key}.png"
    if out.exists():
        return out
    cache.mkdir(parents=True, exist_ok=True)
    with Image.open(src) as img:
        img = img.convert("RGBA" if img.mode in ("RGBA", "LA", "P") else "RGB")
        scale = min(1.0, max_size / max(img.size))
        if scale < 1.0:
            img = img.resize((max(1, round(img.width * scale)), max(1, round(img.height * scale))), Image.LANCZOS)
        tmp = out.with_suffix(f".tmp{os.getpid()}.png")
        img.save(tmp)
    os.replace(tmp, out)
    return out


# -- the renderer ---------------------------------------------------------------------
class FastRenderer:
    """Renders a fixed set of cameras of a robosuite sim from a simplified copy of its scene.

    ``sim`` is robosuite's MjSim and ``xml`` the scene XML it was built from (robosuite's
    ``env.model.get_xml()``); the sim's model and data are only read. All cameras are drawn
    side by side into one offscreen buffer and read back at once (one pipeline flush per
    state instead of one per camera); frames are memoised per physics state.
    """

    def __init__(self, sim, xml: str, cameras: tuple[str, ...], *, image_size: int, settings: FastRenderSettings | None = None):
        self.settings = settings or FastRenderSettings()
        self.image_size = image_size
        self.cameras = tuple(cameras)
        self._sim = sim
        self.model = render_model(sim.model._model, xml, self.settings)
        self.model.vis.global_.offwidth = image_size * len(self.cameras)  # cameras side by side
        self.model.vis.global_.offheight = image_size
        self.model.vis.quality.offsamples = self.settings.msaa_samples
        self.model.vis.quality.numslices = self.settings.primitive_slices  # read when MjrContext builds primitives
        self.model.vis.quality.numstacks = self.settings.primitive_stacks
        self._camera_ids = [self._camera_id(name) for name in self.cameras]
        self.data = mujoco.MjData(self.model)
        self._geom_body = self.model.geom_bodyid.copy()
        rot = np.empty((self.model.ngeom, 9))
        for g in range(self.model.ngeom):
            mujoco.mju_quat2Mat(rot[g], self.model.geom_quat[g])
        self._geom_local_rot = rot.reshape(-1, 3, 3)
        self._geom_local_pos = self.model.geom_pos.copy()
        self._gl = mujoco.GLContext(image_size * len(self.cameras), image_size)
        self._gl.make_current()
        self._con = mujoco.MjrContext(self.model, mujoco.mjtFontScale.mjFONTSCALE_150)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(self.model, maxgeom=1000)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = int(self.settings.reflections)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = int(self.settings.skybox)
        self._option = mujoco.MjvOption()
        self._option.geomgroup[0] = 0  # collision geometry hidden, as in robosuite's camera observations
        self._option.geomgroup[1] = 1
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._perturb = mujoco.MjvPerturb()
        self._base_group = self.model.geom_group.copy()
        cullable = (self._base_group == 1) & (self.model.geom_rbound > 0)  # rbound 0: infinite planes
        self._cullable = np.flatnonzero(cullable) if self.settings.frustum_cull else np.zeros(0, dtype=np.int64)
        self._znear = self.model.vis.map.znear * self.model.stat.extent
        self._cull_radius = self.model.geom_rbound[self._cullable] * 1.05 + 0.01  # margin against popping
        self._option.geomgroup[_CULLED_GROUP] = 0
        self._pixels = np.empty((image_size, image_size * len(self.cameras), 3), dtype=np.uint8)
        self._frames: dict[str, np.ndarray] = {}
        self._frames_key: bytes | None = None

    def _camera_id(self, name: str) -> int:
        cam = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
        if cam < 0:
            raise ValueError(f"camera {name!r} is not in the scene; it has {self.model.ncam} cameras")
        return cam

    def image(self, camera: str) -> np.ndarray:
        """The camera's frame at the current physics state (OpenGL row order, like robosuite)."""
        key = self._state_key()
        if key != self._frames_key:
            self._frames = self.render_all()
            self._frames_key = key
        return self._frames[camera].copy()

    def _state_key(self) -> bytes:
        pm, pd = self._sim.model._model, self._sim.data._data
        parts = (pd.xpos, pd.xmat, pd.cam_xpos, pd.cam_xmat, pd.light_xpos, pm.geom_rgba, pm.site_rgba)
        return b"".join(p.tobytes() for p in parts)

    def render_all(self) -> dict[str, np.ndarray]:
        """Draw every camera at the current physics state in one pass."""
        self._sync()
        self._gl.make_current()
        size = self.image_size
        for k, cam_id in enumerate(self._camera_ids):
            self._camera.fixedcamid = cam_id
            self._cull(cam_id)
            mujoco.mjv_updateScene(
                self.model, self.data, self._option, self._perturb, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self._scene
            )
            mujoco.mjr_render(mujoco.MjrRect(k * size, 0, size, size), self._scene, self._con)
        mujoco.mjr_readPixels(self._pixels, None, mujoco.MjrRect(0, 0, size * len(self.cameras), size), self._con)
        return {name: self._pixels[:, k * size : (k + 1) * size].copy() for k, name in enumerate(self.cameras)}

    def _cull(self, cam_id: int) -> None:
        """Hide geoms outside the camera's view frustum (square viewport) for this camera's pass.

        llvmpipe transforms and lights every vertex it is given, seen or not, on the calling
        thread; MuJoCo submits every geom. The wrist camera sees a small part of the scene."""
        if not len(self._cullable):
            return
        rd = self.data
        q = (rd.geom_xpos[self._cullable] - rd.cam_xpos[cam_id]) @ rd.cam_xmat[cam_id].reshape(3, 3)  # camera frame
        half = np.deg2rad(self.model.cam_fovy[cam_id]) / 2
        c, s = np.cos(half), np.sin(half)
        r = self._cull_radius
        outside_side = np.maximum(np.abs(q[:, 0]), np.abs(q[:, 1])) * c + q[:, 2] * s > r
        behind_near = -q[:, 2] < self._znear - r
        self.model.geom_group[self._cullable] = np.where(outside_side | behind_near, _CULLED_GROUP, 1)

    def _sync(self) -> None:
        """Pose the render copy from the physics data's current frames (no physics call)."""
        pm, pd, rd = self._sim.model._model, self._sim.data._data, self.data
        rd.xpos[:] = pd.xpos
        rd.xmat[:] = pd.xmat
        body_rot = pd.xmat.reshape(-1, 3, 3)[self._geom_body]
        rd.geom_xpos[:] = pd.xpos[self._geom_body] + np.einsum("gij,gj->gi", body_rot, self._geom_local_pos)
        rd.geom_xmat[:] = np.matmul(body_rot, self._geom_local_rot).reshape(-1, 9)
        rd.site_xpos[:] = pd.site_xpos
        rd.site_xmat[:] = pd.site_xmat
        rd.cam_xpos[:] = pd.cam_xpos
        rd.cam_xmat[:] = pd.cam_xmat
        rd.light_xpos[:] = pd.light_xpos
        rd.light_xdir[:] = pd.light_xdir
        self.model.geom_rgba[:] = pm.geom_rgba  # LIBERO and robosuite recolour geoms and sites at run time
        self.model.site_rgba[:] = pm.site_rgba

    def close(self) -> None:
        if self._gl is not None:
            self._gl.make_current()
            self._con.free()
            self._gl.free()
            self._gl = None


def add_camera_observables(inner_env, renderer: FastRenderer) -> None:
    """Register `<camera>_image` observables backed by the fast renderer on a robosuite env.

    They sample at the same instants as robosuite's own camera observables would.
    """
    from robosuite.utils.observables import Observable, sensor

    for name in renderer.cameras:

        @sensor(modality="image")
        def camera_rgb(obs_cache, _name=name):
            return renderer.image(_name)

        inner_env.add_observable(
            Observable(name=f"{name}_image", sensor=camera_rgb, sampling_rate=inner_env.control_freq)
        )
