"""Offscreen renderer of the simulated rig (moderngl on EGL): what each camera sees of a scene lit by
the projector, and the truth behind it.

Light model, per camera pixel (linear units, then the camera):

    radiance = albedo * (ambient + E(x_proj) * visible * cos(incidence) * (d_ref / d)^2)
    DN       = exposure * full_scale / (1 + ambient) * blur(radiance) + shot + read noise, rounded, clipped

``E`` is the light the projector emits at the projector pixel ``x_proj`` the surface point maps to
(projective texturing): the command pattern through the projector's response (gamma, black level),
blurred by its defocus.  ``visible`` comes from a shadow map rendered from the projector; ``d`` is
the distance to the projector centre, ``d_ref`` its `reference_distance_mm`.  With a linear (or
pre-compensated) response the three patterns give exactly the method's ideal model per pixel,
``I_pos = Ib + Ia sin(phi)``, ``I_neg = Ib - Ia sin(phi)``, ``I_white = Ib + Ia`` (up to the small
contrast loss of pixel integration and blur), because the three are shaded from one rasterisation
with identical geometry.

Geometry per camera: one rasterisation straight onto the sensor grid, the lens distortion
(OpenCV model) applied to the vertices (meshes with triangles longer than `MAX_EDGE_PX` pixels
are split at edge midpoints first, so the distortion is linear across each triangle to a few
thousandths of a pixel), shading all patterns at once
into several colour targets, with multi-sample anti-aliasing (``msaa_samples`` coverage samples a
pixel, resolved by averaging) and the fringe evaluated at the pixel centre.

Truth: depth per camera pixel (z in that camera's frame, mm, NaN where no surface) by exact
float64 ray/triangle intersection of the pixel-centre ray with the triangle the rasteriser saw
there; the projector phase ``2 pi x_proj / period_px + phase0_rad`` of the lit points (NaN where
the projector does not light the pixel: shadow, outside its image).
"""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Self

import cv2
import moderngl
import numpy as np
from fringescan.core.records import StereoFrame, Triplet
from fringescan.core.rig import CameraModel
from fringescan.sim.gl import context
from fringescan.sim.mesh import Mesh, midpoint_subdivide
from fringescan.sim.rig import SimRig, apply_rows

CAMERAS = ("left", "right")
PATTERNS = ("pos", "neg", "white")
NEAR_MM, FAR_MM = 50.0, 20000.0


@dataclass(frozen=True)
class RenderOptions:
    """How the cameras turn light into pixels.

    msaa_samples : multi-sample anti-aliasing coverage samples per pixel (0 = off).
    bit_depth : 8 or 16 (PNG output).  color : RGB images (albedo in colour) or grey.
    exposure : fraction of full scale for white on an albedo-1 surface facing the projector at its
        reference distance, ambient light included (the camera is exposed for the brightest white,
        so strong ambient light leaves less range for the fringes).  ambient : ambient light, as a
        fraction of that projector white.
    read_noise_dn : read noise sigma in grey levels of an 8-bit scale (1/255 of full scale),
        whatever the bit depth.  full_well_e : electrons at full scale (shot noise; 0 = none).
    camera_blur_px : Gaussian defocus sigma, camera pixels (0 = sharp).
    noise : add shot and read noise.  seed : noise seed (frame i's noise depends on seed and i only).
    shadow_scale : shadow-map texels per projector pixel along each axis.
    profile_oversample : samples per projector pixel of the 1-D fringe profiles (at most what a
        16384-texel texture holds).
    frame_rate_hz : triplets per second (the ``t`` of each frame's meta.json).
    pattern_interval_frames : time between the pos, neg and white exposures of a frame, in frames
        (1/3 = back-to-back at three times the frame rate).  With a moving scene the three images
        then see the scene at t, t + dt, t + 2 dt, as a real sequential capture does; 0 (the
        default) shows all three at t, where the ideal model holds.  Truth is at t.
    """

    msaa_samples: int = 4
    bit_depth: int = 8
    color: bool = False
    exposure: float = 0.85
    ambient: float = 0.05
    read_noise_dn: float = 1.5
    full_well_e: float = 12000.0
    camera_blur_px: float = 0.3
    noise: bool = True
    seed: int = 0
    shadow_scale: int = 2
    profile_oversample: int = 12
    frame_rate_hz: float = 20.0
    pattern_interval_frames: float = 0.0

    def __post_init__(self) -> None:
        if self.msaa_samples not in (0, 1, 2, 4, 8):
            raise ValueError(f"msaa_samples must be 0, 1, 2, 4 or 8, got {self.msaa_samples}")
        if self.bit_depth not in (8, 16):
            raise ValueError(f"bit_depth must be 8 or 16, got {self.bit_depth}")
        for name in ("exposure", "ambient", "read_noise_dn", "full_well_e", "camera_blur_px"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite value >= 0, got {v}")
        if not 1 <= int(self.shadow_scale) <= 4:
            raise ValueError(f"shadow_scale must be 1..4, got {self.shadow_scale}")
        if self.profile_oversample < 1:
            raise ValueError(f"profile_oversample must be >= 1, got {self.profile_oversample}")
        if self.frame_rate_hz <= 0:
            raise ValueError(f"frame_rate_hz must be > 0, got {self.frame_rate_hz}")
        if not 0 <= self.pattern_interval_frames < 1:
            raise ValueError(f"pattern_interval_frames must be in [0, 1), got {self.pattern_interval_frames}")


_VERT_CAMERA = """
#version 430
in vec3 in_pos; in vec3 in_normal; in vec2 in_uv;
uniform mat3 Rc; uniform vec3 Tc; uniform mat3 Kc;
uniform float dist[12];   // OpenCV k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4
uniform float r2_max;     // beyond the image's corners the polynomial is held (it may fold back)
uniform vec2 image_size;
uniform vec2 depth_ab;
out vec3 v_world; out vec3 v_normal; out vec2 v_uv;
#ifdef SHADE
uniform mat3 Rp; uniform vec3 Tp; uniform mat3 Kp; uniform vec3 proj_centre; uniform vec3 cam_centre;
uniform float ref_dist; uniform float shadow_texel_px;   // projector pixels per shadow texel
out vec3 v_q;      // Kp (Rp X + Tp): projector pixel coordinates times depth (linear in X)
out float v_irr;   // cos(incidence) (d_ref / d)^2: smooth, interpolated across the small triangles
out float v_zref;  // projector depth minus the shadow bias
#endif
void main() {
    vec3 Xc = Rc * in_pos + Tc;
    float z = Xc.z;
    float x = Xc.x / z, y = Xc.y / z;
    float r2 = min(x * x + y * y, r2_max);
    float r4 = r2 * r2, r6 = r4 * r2;
    float radial = (1.0 + dist[0] * r2 + dist[1] * r4 + dist[4] * r6) /
                   (1.0 + dist[5] * r2 + dist[6] * r4 + dist[7] * r6);
    float xd = x * radial + 2.0 * dist[2] * x * y + dist[3] * (r2 + 2.0 * x * x) + dist[8] * r2 + dist[9] * r4;
    float yd = y * radial + dist[2] * (r2 + 2.0 * y * y) + 2.0 * dist[3] * x * y + dist[10] * r2 + dist[11] * r4;
    vec3 p = Kc * vec3(xd, yd, 1.0);
    // pixel (0, 0) is the centre of the top-left pixel; rows go down the image and up in GL, so the
    // framebuffer read back row by row is the image, top row first
    vec2 ndc = 2.0 * (p.xy + 0.5) / image_size - 1.0;
    gl_Position = vec4(ndc * z, depth_ab.x * z + depth_ab.y, z);
    v_world = in_pos; v_normal = in_normal; v_uv = in_uv;
#ifdef SHADE
    vec3 n = normalize(in_normal);
    if (dot(n, cam_centre - in_pos) < 0.0) n = -n;   // the side the camera sees
    vec3 Xp = Rp * in_pos + Tp;
    v_q = Kp * Xp;
    vec3 L = proj_centre - in_pos;
    float d = length(L);
    float cosi = dot(n, L / d);
    v_irr = cosi * (ref_dist / d) * (ref_dist / d);
    float c = max(cosi, 0.05);
    float texel_mm = Xp.z * shadow_texel_px / Kp[0][0];
    v_zref = Xp.z - (0.05 + 1.5 * texel_mm * sqrt(max(1.0 - c * c, 0.0)) / c);
#endif
}
"""

_FRAG_SHADE = """
in vec3 v_world; in vec3 v_normal; in vec2 v_uv;
in vec3 v_q; in float v_irr; in float v_zref;
uniform vec2 proj_size; uniform int profile_1d; uniform float ambient; uniform vec2 depth_ab;
uniform sampler2DShadow shadow_map;   // projector depth, compared with 2x2 bilinear filtering (PCF)
uniform sampler2D albedo;
uniform sampler2D patterns;           // emitted light: NPAT channels (pos, neg, white)
layout(location = 0) out vec4 out0;
#if NPAT > 1 && !defined(PACKED)
layout(location = 1) out vec4 out1;
layout(location = 2) out vec4 out2;
#endif
void main() {
    vec2 xp = v_q.xy / v_q.z;   // exact per pixel: projective texturing
    float lit = 0.0;
    if (v_q.z > 0.0 && v_irr > 0.0 && xp.x > -0.5 && xp.y > -0.5
            && xp.x < proj_size.x - 0.5 && xp.y < proj_size.y - 0.5) {
        float ref = 0.5 * (depth_ab.x + depth_ab.y / v_zref) + 0.5;   // window depth of v_zref
        lit = texture(shadow_map, vec3((xp + 0.5) / proj_size, ref));
    }
    float irr = lit * max(v_irr, 0.0);
    vec3 alb = texture(albedo, vec2(v_uv.x, 1.0 - v_uv.y)).rgb;
#ifndef COLOR
    alb = vec3(dot(alb, vec3(0.299, 0.587, 0.114)));
#endif
    vec2 pt = vec2((xp.x + 0.5) / proj_size.x, profile_1d == 1 ? 0.5 : (xp.y + 0.5) / proj_size.y);
    vec4 e = texture(patterns, pt);
#ifdef PACKED
    // grey, three patterns: one RGBA target holds pos, neg, white
    out0 = vec4(alb.r * (ambient + irr * e.rgb), 1.0);
#else
    out0 = vec4(alb * (ambient + irr * e.r), 1.0);
#if NPAT > 1
    out1 = vec4(alb * (ambient + irr * e.g), 1.0);
    out2 = vec4(alb * (ambient + irr * e.b), 1.0);
#endif
#endif
}
"""

_FRAG_ID = """
#version 430
in vec3 v_world; in vec3 v_normal; in vec2 v_uv;
layout(location = 0) out float out_id;   // exact for ids below 2^24
void main() { out_id = float(gl_PrimitiveID + 1); }
"""

_VERT_PROJ = """
#version 430
in vec3 in_pos;
uniform mat3 Rp; uniform vec3 Tp; uniform mat3 Kp; uniform vec2 proj_size; uniform vec2 depth_ab;
out float v_z;
void main() {
    vec3 Xp = Rp * in_pos + Tp;
    vec3 q = Kp * Xp;
    gl_Position = vec4(2.0 * (q.x + 0.5 * q.z) / proj_size.x - q.z,
                       2.0 * (q.y + 0.5 * q.z) / proj_size.y - q.z,
                       depth_ab.x * Xp.z + depth_ab.y, Xp.z);
    v_z = Xp.z;
}
"""

_FRAG_PROJ_DEPTH = """
#version 430
in float v_z;
void main() { }   // depth only
"""

_FRAG_PROJ_ID = """
#version 430
in float v_z;
layout(location = 0) out float out_id;   // exact for ids below 2^24
void main() { out_id = float(gl_PrimitiveID + 1); }
"""

_POOL = None


def _pool():
    global _POOL
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor

        _POOL = ThreadPoolExecutor(max_workers=2, thread_name_prefix="sim-camera")
    return _POOL


def _mat(m: np.ndarray) -> bytes:
    """numpy (row-major) 3x3 -> GLSL mat3 bytes (column-major)."""
    return np.ascontiguousarray(np.asarray(m, np.float32).T).tobytes()


def _vec(v) -> bytes:
    return np.asarray(v, np.float32).tobytes()


def _depth_ab() -> tuple[float, float]:
    n, f = NEAR_MM, FAR_MM
    return (f + n) / (f - n), -2.0 * f * n / (f - n)


def undistort_pixels(cam: CameraModel, xy: np.ndarray) -> np.ndarray:
    """Normalised pinhole coordinates (N, 2) float64 of distorted pixel positions xy (N, 2)."""
    pts = np.ascontiguousarray(np.asarray(xy, np.float64).reshape(-1, 1, 2))
    if not np.any(cam.dist):
        K = cam.K
        y = (pts[:, 0, 1] - K[1, 2]) / K[1, 1]
        x = (pts[:, 0, 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
        return np.stack([x, y], 1)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):
        out = cv2.undistortPointsIter(pts, cam.K, cam.dist, None, None, crit)
    else:
        out = cv2.undistortPoints(pts, cam.K, cam.dist, criteria=crit)
    return out.reshape(-1, 2)


@dataclass
class _CameraTarget:
    """GPU objects and geometry of one camera."""

    name: str
    cam: CameraModel
    R: np.ndarray
    T: np.ndarray
    dist12: np.ndarray                            # (12,) float32 distortion for the shader
    r2_max: float                                 # squared normalised radius covering the image
    rays: np.ndarray                              # (H*W, 2) normalised coords of pixel centres
    fbo: dict = field(default_factory=dict)      # npat -> (msaa fbo, resolved fbo)
    id_fbo: object = None


class Renderer:
    """Renders ``scene`` (see `fringescan.sim.scenes`) as seen by ``sim_rig``'s cameras.

    Keeps its GL objects alive between calls: build one per (rig, scene) and call it many times.
    All calls must come from the thread that created the process's GL context (`fringescan.sim.gl`).
    """

    def __init__(self, sim_rig: SimRig, scene, options: RenderOptions | None = None):
        if not isinstance(sim_rig, SimRig):
            raise ValueError(f"sim_rig must be a SimRig, got {type(sim_rig).__name__}")  # noqa: TRY004 (bad input is a ValueError here)
        if not hasattr(scene, "mesh_at"):
            raise ValueError(f"scene must have mesh_at(t), got {type(scene).__name__}")
        self.rig = sim_rig
        self.scene = scene
        self.options = options if options is not None else RenderOptions()
        self.ctx = context()
        self.ctx.disable(moderngl.CULL_FACE | moderngl.BLEND)  # both sides of every triangle, no blending
        self._rng = np.random.default_rng([self.options.seed, 0x5EED])
        packed = "" if self.options.color else "#define PACKED\n"
        npat_defs = {1: "#version 430\n#define NPAT 1\n", 3: "#version 430\n#define NPAT 3\n" + packed}
        color = "#define COLOR\n" if self.options.color else ""
        self._shade = {k: self.ctx.program(vertex_shader=_VERT_CAMERA.replace("#version 430", "#version 430\n#define SHADE"),
                                           fragment_shader=h + color + _FRAG_SHADE)
                       for k, h in npat_defs.items()}
        self._cam_id = self.ctx.program(vertex_shader=_VERT_CAMERA, fragment_shader=_FRAG_ID)
        self._proj_depth = self.ctx.program(vertex_shader=_VERT_PROJ, fragment_shader=_FRAG_PROJ_DEPTH)
        self._proj_id = self.ctx.program(vertex_shader=_VERT_PROJ, fragment_shader=_FRAG_PROJ_ID)

        proj = sim_rig.projector
        ss = int(self.options.shadow_scale)
        self._shadow_size = (proj.size[0] * ss, proj.size[1] * ss)
        self._shadow_tex = self.ctx.depth_texture(self._shadow_size)
        self._shadow_tex.compare_func = "<="
        self._shadow_tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self._shadow_tex.repeat_x = self._shadow_tex.repeat_y = False
        self._shadow_fbo = self.ctx.framebuffer(depth_attachment=self._shadow_tex)
        self._proj_id_tex = None

        mesh0 = scene.mesh_at(0.0)
        # the lens distortion is applied per vertex: split coarse triangles until each spans a few
        # tens of pixels at most, so the distortion is linear across it (the surface is unchanged)
        self._refine = self._refine_levels(mesh0)
        mesh0 = refine(mesh0, self._refine)
        tex = np.ascontiguousarray(mesh0.texture)
        self._albedo = self.ctx.texture((tex.shape[1], tex.shape[0]), 3, tex.tobytes())
        self._albedo.build_mipmaps()
        # bilinear within the nearest mip level: half the texel reads of trilinear, no aliasing
        self._albedo.filter = (moderngl.LINEAR_MIPMAP_NEAREST, moderngl.LINEAR)
        self._albedo.repeat_x = self._albedo.repeat_y = False
        self._nverts, self._nfaces = len(mesh0.vertices), len(mesh0.faces)
        self._vbo = self.ctx.buffer(reserve=self._nverts * 32)
        self._ibo = self.ctx.buffer(mesh0.faces.astype(np.int32).tobytes())
        self._vaos: dict = {}
        self._mesh: Mesh | None = None
        self._mesh_t: float | None = None
        self._shadow_t: float | None = None
        self._profiles: dict = {}
        self._image_cache: dict = {}
        self._ring = None
        self._truth_cache = None
        self._targets = {name: self._make_target(name) for name in CAMERAS}

    def release(self) -> None:
        """Free the GL objects now (they are also freed when the renderer is garbage collected)."""
        objs = [self._shadow_tex, self._shadow_fbo, self._albedo, self._vbo, self._ibo, *self._vaos.values()]
        objs += [t for t, *_ in self._image_cache.values()] + list(self._profiles.values())
        if self._proj_id_tex is not None:
            objs += [self._proj_id_tex, self._proj_id_fbo.depth_attachment, self._proj_id_fbo]
            self._proj_id_tex = None
        for tgt in self._targets.values():
            for ms_fbo, fin_fbo in tgt.fbo.values():
                for fbo in (ms_fbo, fin_fbo):
                    if fbo is not None:
                        objs += [*fbo.color_attachments, fbo.depth_attachment, fbo]
            if tgt.id_fbo is not None:
                objs += [*tgt.id_fbo.color_attachments, tgt.id_fbo.depth_attachment, tgt.id_fbo]
            tgt.fbo.clear()
            tgt.id_fbo = None
        for o in objs:
            if o is not None:
                o.release()
        self._vaos.clear()
        self._image_cache.clear()
        self._profiles.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    # ---- set-up -------------------------------------------------------------------------------
    def _make_target(self, name: str) -> _CameraTarget:
        cam = self.rig.camera(name)
        R, T = self.rig.pose(name)
        if cam.dist.size == 14 and np.any(cam.dist[12:]):
            raise ValueError(f"{name} camera: the simulator does not model tilted sensors (dist[12:14] != 0)")
        d12 = np.zeros(12, np.float32)
        d12[: min(12, cam.dist.size)] = cam.dist[:12]
        w, h = cam.size
        cx, cy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        rays = undistort_pixels(cam, np.stack([cx.ravel(), cy.ravel()], 1))
        r2 = float(np.max(np.sum(rays ** 2, 1)))
        return _CameraTarget(name, cam, R, T, d12, 1.3 * r2 + 1e-6, rays)

    def _layout(self, npat: int) -> tuple[int, int]:
        """(colour targets, components each): grey triplets go packed into one RGBA target."""
        if self.options.color:
            return npat, 3
        return (1, 4) if npat == 3 else (1, 1)

    def _fbos(self, tgt: _CameraTarget, npat: int):
        if npat not in tgt.fbo:
            ntgt, comps = self._layout(npat)
            size = tgt.cam.size
            samples = int(self.options.msaa_samples)
            if samples > 1:
                ms = [self.ctx.renderbuffer(size, comps, samples=samples, dtype="f4") for _ in range(ntgt)]
                ms_fbo = self.ctx.framebuffer(ms, self.ctx.depth_renderbuffer(size, samples=samples))
            else:
                ms_fbo = None
            fin = [self.ctx.renderbuffer(size, comps, dtype="f4") for _ in range(ntgt)]
            fin_fbo = self.ctx.framebuffer(fin, self.ctx.depth_renderbuffer(size) if ms_fbo is None else None)
            tgt.fbo[npat] = (ms_fbo, fin_fbo)
        return tgt.fbo[npat]

    def _vao(self, prog):
        key = id(prog)
        if key not in self._vaos:
            if prog in (self._proj_depth, self._proj_id):
                fmt = [(self._vbo, "3f 20x", "in_pos")]
            else:
                fmt = [(self._vbo, "3f 3f 2f", "in_pos", "in_normal", "in_uv")]
            self._vaos[key] = self.ctx.vertex_array(prog, fmt, index_buffer=self._ibo, index_element_size=4,
                                                  skip_errors=True)
        return self._vaos[key]

    # ---- geometry -----------------------------------------------------------------------------
    def mesh_at(self, t: float) -> Mesh:
        """The scene's mesh at t (uploaded to the GPU)."""
        static = bool(getattr(self.scene, "static", False))
        if self._mesh is not None and (static or self._mesh_t == t):
            return self._mesh
        mesh = refine(self.scene.mesh_at(t), self._refine)
        if len(mesh.vertices) != self._nverts or len(mesh.faces) != self._nfaces:
            raise ValueError(f"scene changed topology at t={t}: {len(mesh.vertices)} vertices, "
                             f"expected {self._nverts}")
        data = np.concatenate([mesh.vertices.astype(np.float32), mesh.vertex_normals().astype(np.float32),
                               mesh.uv.astype(np.float32)], axis=1)
        self._vbo.write(np.ascontiguousarray(data).tobytes())
        self._mesh, self._mesh_t, self._shadow_t = mesh, t, None
        return mesh

    MAX_EDGE_PX = 32.0

    def _refine_levels(self, mesh: Mesh) -> int:
        """Midpoint subdivisions needed for every edge to span at most `MAX_EDGE_PX` pixels."""
        v, f = mesh.vertices, mesh.faces
        longest = 0.0
        for name in CAMERAS:
            cam = self.rig.camera(name)
            if not np.any(cam.dist):
                continue
            R, T = self.rig.pose(name)
            z = apply_rows(v, R, T)[:, 2]
            for a, b in ((0, 1), (1, 2), (2, 0)):
                za, zb = z[f[:, a]], z[f[:, b]]
                front = (za > NEAR_MM) & (zb > NEAR_MM)
                length = np.linalg.norm(v[f[front, a]] - v[f[front, b]], axis=1)
                px = length * cam.K[0, 0] / np.minimum(za[front], zb[front])
                longest = max(longest, float(px.max(initial=0.0)))
        return int(min(6, max(0, np.ceil(np.log2(max(longest, 1.0) / self.MAX_EDGE_PX)))))

    def _set_proj_uniforms(self, prog) -> None:
        p = self.rig.projector
        prog["Rp"].write(_mat(p.R))
        prog["Tp"].write(_vec(p.T))
        prog["Kp"].write(_mat(p.K))
        prog["proj_size"].write(_vec(p.size))

    def _shadow_pass(self, t: float) -> None:
        self.mesh_at(t)  # resets _shadow_t when it uploads new geometry
        if self._shadow_t is not None:
            return
        prog = self._proj_depth
        self._set_proj_uniforms(prog)
        prog["depth_ab"].write(_vec(_depth_ab()))
        self._shadow_fbo.use()
        self._shadow_fbo.clear(depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._vao(prog).render()
        self._shadow_t = t

    def _camera_uniforms(self, prog, tgt: _CameraTarget) -> None:
        prog["Rc"].write(_mat(tgt.R))
        prog["Tc"].write(_vec(tgt.T))
        prog["Kc"].write(_mat(tgt.cam.K))
        prog["dist"].write(tgt.dist12.tobytes())
        prog["r2_max"].value = tgt.r2_max
        prog["image_size"].write(_vec(tgt.cam.size))
        prog["depth_ab"].write(_vec(_depth_ab()))

    # ---- projector light ------------------------------------------------------------------------
    def _profile_texture(self, profiles: np.ndarray):
        """(npat, n) float32 emitted-light profiles along projector x -> an (n, 1) texture, npat channels."""
        npat, n = profiles.shape
        data = np.ascontiguousarray(profiles.T, np.float32)  # (n, npat): one texel holds all patterns
        tex = self.ctx.texture((n, 1), npat, data.tobytes(), dtype="f4")
        tex.repeat_x = tex.repeat_y = False
        return tex

    def fringe_profiles(self, names: tuple[str, ...] = PATTERNS) -> np.ndarray:
        """Emitted light along projector x for the named patterns, (len(names), n) float32 in 0..1.

        The pattern command is ``0.5 + 0.5 sin(phase)`` (pos), ``0.5 - 0.5 sin(phase)`` (neg), 1
        (white), 0 (black), evaluated at every sample (or per projector column when the projector is
        pixelated), pre-compensated for gamma when the projector says so, quantised to its levels,
        passed through its response and blurred by its defocus.
        """
        p = self.rig.projector
        ov = max(1, min(int(self.options.profile_oversample), 16384 // p.size[0]))
        n = p.size[0] * ov
        x = (np.arange(n) + 0.5) / ov - 0.5
        if p.pixelated:
            x = np.round(x)
        s = np.sin(p.phase_of_column(x))
        out = []
        for name in names:
            if name == "pos":
                want = 0.5 + 0.5 * s
            elif name == "neg":
                want = 0.5 - 0.5 * s
            elif name == "white":
                want = np.ones(n)
            elif name == "black":
                want = np.zeros(n)
            else:
                raise ValueError(f"pattern must be one of pos, neg, white, black, got {name!r}")
            cmd = want ** (1.0 / p.gamma) if p.precompensated else want
            if p.levels:
                cmd = np.round(cmd * (p.levels - 1)) / (p.levels - 1)
            emitted = p.response(cmd)
            if p.precompensated:
                # the inverse response undoes the gamma, not the black level: emitted = b + (1-b) want
                emitted = p.black_level + (1 - p.black_level) * np.clip(cmd, 0, 1) ** p.gamma
            out.append(self._defocus_1d(emitted, p.defocus_px * ov))
        return np.asarray(out, np.float32)

    @staticmethod
    def _defocus_1d(row: np.ndarray, sigma: float) -> np.ndarray:
        if sigma <= 0:
            return row
        r = int(np.ceil(4 * sigma))
        k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
        return np.convolve(np.pad(row, r, mode="edge"), k / k.sum(), mode="valid")

    def _pattern_texture(self, projector_image) -> tuple[object, int, int]:
        """(texture array, npat, profile_1d flag) for a pattern name or a projector image."""
        if isinstance(projector_image, str):
            key = ("name", projector_image)
            if key not in self._profiles:
                self._profiles[key] = self._profile_texture(self.fringe_profiles((projector_image,)))
            return self._profiles[key], 1, 1
        img = np.asarray(projector_image)
        p = self.rig.projector
        if img.ndim == 3 and img.shape[2] == 3:
            img = img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        if img.shape[:2] != (p.size[1], p.size[0]) or img.ndim != 2:
            raise ValueError(f"projector_image must be (height, width) = ({p.size[1]}, {p.size[0]}) "
                             f"or that with 3 channels, got {np.asarray(projector_image).shape}")
        if img.dtype == np.uint8:
            cmd = img / 255.0
        elif img.dtype == np.uint16:
            cmd = img / 65535.0
        elif np.issubdtype(img.dtype, np.floating):
            cmd = np.clip(img.astype(np.float64), 0, 1)
        else:
            raise ValueError(f"projector_image must be uint8, uint16 or float in 0..1, got {img.dtype}")
        key = ("image", hashlib.blake2b(np.ascontiguousarray(cmd).tobytes(), digest_size=16).hexdigest())
        if key in self._image_cache:
            return self._image_cache[key]
        emitted = p.response(cmd)
        if np.all(emitted == emitted[:1]):
            # vertical pattern: a fine 1-D profile of square projector pixels, blurred
            ov = max(1, min(int(self.options.profile_oversample), 16384 // p.size[0]))
            row = np.repeat(emitted[0], ov)
            tex = self._profile_texture(self._defocus_1d(row, p.defocus_px * ov)[None, :])
            entry = (tex, 1, 1)
        else:
            up = 2
            big = np.repeat(np.repeat(emitted, up, 0), up, 1).astype(np.float32)
            if p.defocus_px > 0:
                big = cv2.GaussianBlur(big, (0, 0), p.defocus_px * up)
            tex = self.ctx.texture((big.shape[1], big.shape[0]), 1, big.tobytes(), dtype="f4")
            tex.repeat_x = tex.repeat_y = False
            entry = (tex, 1, 0)
        if len(self._image_cache) > 16:
            self._image_cache.pop(next(iter(self._image_cache)))
        self._image_cache[key] = entry
        return entry

    # ---- rendering ------------------------------------------------------------------------------
    def render_linear(self, t: float, projector_image="white", _tex=None) -> dict[str, np.ndarray]:
        """Noise-free linear radiance (before exposure and camera blur) for each camera.

        projector_image : a pattern name ("pos", "neg", "white", "black"; analytic fringes of the
            projector model) or a projector image (H_p, W_p) uint8/uint16/float 0..1 (the command).
        Returns {"left": (H, W) or (H, W, 3) float32, "right": ...}.
        """
        tex, npat, flag = _tex if _tex is not None else self._pattern_texture(projector_image)
        out = self._render(t, tex, npat, flag)
        return {k: v[0] for k, v in out.items()} if npat == 1 else out

    def _render(self, t: float, pattern_tex, npat: int, profile_1d: int) -> dict[str, np.ndarray]:
        self._shadow_pass(t)
        p = self.rig.projector
        prog = self._shade[npat]
        self._set_proj_uniforms(prog)
        prog["proj_centre"].write(_vec(p.centre))
        for key, value in (("ref_dist", float(p.reference_distance_mm)), ("ambient", float(self.options.ambient)),
                           ("shadow_texel_px", 1.0 / float(self.options.shadow_scale)),
                           ("profile_1d", int(profile_1d)), ("shadow_map", 0), ("albedo", 1), ("patterns", 2)):
            if key in prog:  # a uniform the compiler found unused is not there
                prog[key].value = value
        result = {}
        for name, tgt in self._targets.items():
            ms_fbo, fin_fbo = self._fbos(tgt, npat)
            self._camera_uniforms(prog, tgt)
            prog["cam_centre"].write(_vec(-tgt.R.T @ tgt.T))
            target = ms_fbo if ms_fbo is not None else fin_fbo
            target.use()
            target.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
            self.ctx.enable(moderngl.DEPTH_TEST)
            self._shadow_tex.use(0)
            self._albedo.use(1)
            pattern_tex.use(2)
            self._vao(prog).render()
            w, h = tgt.cam.size
            if ms_fbo is not None:
                self.ctx.copy_framebuffer(fin_fbo, ms_fbo)  # resolve: average the coverage samples
            _, comps = self._layout(npat)
            if not self.options.color and npat == 3:
                raw = np.frombuffer(fin_fbo.read(components=4, dtype="f4"), np.float32).reshape(h, w, 4)
                result[name] = np.ascontiguousarray(np.moveaxis(raw[..., :3], 2, 0))
            else:
                imgs = []
                for k in range(npat):
                    raw = fin_fbo.read(components=comps, attachment=k, dtype="f4")
                    imgs.append(np.frombuffer(raw, np.float32).reshape((h, w, comps) if comps == 3 else (h, w)))
                result[name] = np.stack(imgs)
        return result

    def _to_camera(self, radiance: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Linear radiance -> camera image: exposure, defocus, shot + read noise, rounding, clipping."""
        o = self.options
        full = 255.0 if o.bit_depth == 8 else 65535.0
        # exposure set for the brightest white: projector white plus the ambient light
        dn = np.multiply(radiance, np.float32(o.exposure * full / (1.0 + o.ambient)), dtype=np.float32)
        if o.camera_blur_px > 0:
            dn = cv2.GaussianBlur(dn, (0, 0), o.camera_blur_px)
        if o.noise and rng is not None:
            # variance in DN^2: read noise, plus signal / gain for shot noise (gain in e-/DN)
            sigma = np.maximum(dn, 0) if o.full_well_e > 0 else np.zeros_like(dn)
            sigma *= np.float32(full / o.full_well_e) if o.full_well_e > 0 else np.float32(0)
            sigma += np.float32((o.read_noise_dn * full / 255.0) ** 2)
            np.sqrt(sigma, out=sigma)
            noise = rng.standard_normal(dn.shape, dtype=np.float32)
            noise *= sigma
            dn += noise
        np.rint(dn, out=dn)
        np.clip(dn, 0, full, out=dn)
        return dn.astype(np.uint8 if o.bit_depth == 8 else np.uint16)

    def render_images(self, t: float, projector_image="white", seed=None) -> dict[str, np.ndarray]:
        """What both cameras grab at time t while the projector shows ``projector_image``.

        projector_image : a pattern name ("pos", "neg", "white", "black") or a projector image
            (H_p, W_p) uint8/uint16/float (the command the projector is sent).
        seed : noise seed for this grab (default: the renderer's running generator, fresh noise
            each call).
        Returns {"left": (H, W) uint8/uint16 (or (H, W, 3) with color), "right": ...}.
        """
        lin = self.render_linear(t, projector_image)
        out = {}
        for i, name in enumerate(CAMERAS):
            rng = self._rng if seed is None else np.random.default_rng([int(seed), i])
            out[name] = self._to_camera(lin[name], rng)
        return out

    def render_frame(self, index: int) -> StereoFrame:
        """Frame ``index`` of a session: pos/neg/white for both cameras at t = index, noise seeded by
        (options.seed, index) so a frame renders the same bytes whatever was rendered before."""
        if int(index) != index or index < 0:
            raise ValueError(f"index must be an integer >= 0, got {index}")
        key = ("frame",)
        if key not in self._profiles:
            self._profiles[key] = self._profile_texture(self.fringe_profiles(PATTERNS))
        dt = float(self.options.pattern_interval_frames)
        if dt > 0 and not getattr(self.scene, "static", False):
            # sequential capture: each pattern sees the scene where it is at its own exposure
            per = [self.render_linear(index + k * dt, name) for k, name in enumerate(PATTERNS)]
            lin = {cam: np.stack([p[cam] for p in per]) for cam in CAMERAS}
        else:
            lin = self._render(float(index), self._profiles[key], 3, 1)
        jobs = [(ci, name, k) for ci, name in enumerate(CAMERAS) for k in range(3)]

        def camera(job):
            ci, name, k = job
            return self._to_camera(lin[name][k], np.random.default_rng([self.options.seed, int(index), ci, k]))

        # numpy and OpenCV release the GIL in the big array operations: two threads use both cores
        imgs = list(_pool().map(camera, jobs))
        trip = {name: Triplet(*imgs[3 * ci: 3 * ci + 3]) for ci, name in enumerate(CAMERAS)}
        meta = {"t": index / self.options.frame_rate_hz}
        return StereoFrame(int(index), trip["left"], trip["right"], meta)

    # ---- truth -----------------------------------------------------------------------------------
    def _id_pass_camera(self, tgt: _CameraTarget) -> np.ndarray:
        if tgt.id_fbo is None:
            tex = self.ctx.renderbuffer(tgt.cam.size, 1, dtype="f4")
            tgt.id_fbo = self.ctx.framebuffer([tex], self.ctx.depth_renderbuffer(tgt.cam.size))
        prog = self._cam_id
        self._camera_uniforms(prog, tgt)
        tgt.id_fbo.use()
        tgt.id_fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._vao(prog).render()
        raw = tgt.id_fbo.read(components=1, dtype="f4")
        return np.frombuffer(raw, np.float32).reshape(tgt.cam.size[1], tgt.cam.size[0])

    def _id_pass_projector(self) -> np.ndarray:
        if self._proj_id_tex is None:
            self._proj_id_tex = self.ctx.texture(self._shadow_size, 1, dtype="f4")
            self._proj_id_fbo = self.ctx.framebuffer([self._proj_id_tex],
                                                     self.ctx.depth_renderbuffer(self._shadow_size))
        prog = self._proj_id
        self._set_proj_uniforms(prog)
        prog["depth_ab"].write(_vec(_depth_ab()))
        self._proj_id_fbo.use()
        self._proj_id_fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self._vao(prog).render()
        raw = self._proj_id_fbo.read(components=1, dtype="f4")
        return np.frombuffer(raw, np.float32).reshape(self._shadow_size[1], self._shadow_size[0])

    def truth_maps(self, t: float) -> dict[str, dict[str, np.ndarray]]:
        """Truth per camera at time t: {"left": {"depth": (H, W) float32 mm (z in that camera's frame,
        NaN where no surface), "phase": (H, W) float32 rad (projector phase of the lit surface point,
        NaN where unlit), "points": (H, W, 3) float64 mm in the left frame (NaN where no surface)},
        "right": ...}."""
        mesh = self.mesh_at(t)
        if self._truth_cache is not None and self._truth_cache[0] is mesh:
            return self._truth_cache[1]   # a static scene: the same truth every frame
        out = self._truth_maps(mesh)
        self._truth_cache = (mesh, out)
        return out

    def _truth_maps(self, mesh: Mesh) -> dict[str, dict[str, np.ndarray]]:
        V = mesh.vertices
        F = mesh.faces.astype(np.int64)
        p = self.rig.projector
        pid = self._id_pass_projector()
        out = {}
        for name, tgt in self._targets.items():
            ids = self._id_pass_camera(tgt)
            w, h = tgt.cam.size
            rays = tgt.rays
            d = np.concatenate([rays, np.ones((len(rays), 1))], 1)
            Vc = apply_rows(V, tgt.R, tgt.T)
            best = np.full(len(rays), np.nan)
            best_tri = np.full(len(rays), -1, np.int64)
            # the triangle rasterised at the pixel centre first
            tri0 = ids.reshape(-1).astype(np.int64) - 1
            todo = np.flatnonzero(tri0 >= 0)
            z = _ray_triangle_depth(d[todo], Vc[F[tri0[todo]]])
            ok = np.isfinite(z)
            best[todo[ok]] = z[ok]
            best_tri[todo[ok]] = tri0[todo[ok]]
            # the rasteriser snaps vertices to 1/256 px: a ray just past an edge belongs to a
            # neighbour, possibly a sliver covering no pixel centre; search the triangles around
            # the vertices of those rasterised in the 3x3 neighbourhood
            miss = np.flatnonzero(np.isnan(best) & (tri0 >= 0))
            if miss.size:
                if self._ring is None:  # same topology at every t
                    self._ring = _vertex_triangles(F, len(V))
                ring = self._ring
                for i in miss:
                    y, x = divmod(int(i), w)
                    near = ids[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2].reshape(-1).astype(np.int64) - 1
                    near = near[near >= 0]
                    cand = np.unique(np.concatenate([ring(F[t]) for t in np.unique(near)]))
                    zc = _ray_triangle_depth(np.repeat(d[i:i + 1], len(cand), 0), Vc[F[cand]])
                    if np.any(np.isfinite(zc)):
                        k = int(np.nanargmin(zc))
                        best[i], best_tri[i] = zc[k], cand[k]
            depth = best.reshape(h, w)
            Xc = d * best[:, None]
            Xl = apply_rows(Xc - tgt.T, tgt.R.T)        # R^T (Xc - T)
            # lit: the projector sees this point first (its triangle, or one within 0.05 mm)
            xp = p.project(Xl)
            Xp_z = apply_rows(Xl, p.R, p.T)[:, 2]
            inside = np.isfinite(best) & (xp[:, 0] > -0.5) & (xp[:, 0] < p.size[0] - 0.5) & \
                (xp[:, 1] > -0.5) & (xp[:, 1] < p.size[1] - 0.5) & (Xp_z > 0)
            lit = np.zeros(len(rays), bool)
            idx = np.flatnonzero(inside)
            ss = int(self.options.shadow_scale)
            pc = np.clip(np.floor((xp[idx, 0] + 0.5) * ss).astype(np.int64), 0, pid.shape[1] - 1)
            pr = np.clip(np.floor((xp[idx, 1] + 0.5) * ss).astype(np.int64), 0, pid.shape[0] - 1)
            ptri = pid[pr, pc].astype(np.int64) - 1
            same = ptri == best_tri[idx]
            other = np.flatnonzero(~same & (ptri >= 0))
            if other.size:
                # distance along the projector ray to the triangle the projector saw there
                Cp = p.centre
                dirs = Xl[idx[other]] - Cp
                Vp = V - Cp
                zt = _ray_triangle_depth(dirs, Vp[F[ptri[other]]], plane_only=True)
                same[other] = np.abs(zt - 1.0) * np.linalg.norm(dirs, axis=1) < 0.05
            lit[idx] = same
            # facing the projector
            n_tri = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
            okt = best_tri >= 0
            facing = np.zeros(len(rays), bool)
            cam_c = -tgt.R.T @ tgt.T
            nt = n_tri[best_tri[okt]]
            s_cam = np.sign(np.einsum("ij,ij->i", nt, cam_c - Xl[okt]))
            facing[okt] = np.einsum("ij,ij->i", nt * s_cam[:, None], p.centre - Xl[okt]) > 0
            lit &= facing
            phase = np.where(lit, p.phase_of_column(xp[:, 0]), np.nan)
            out[name] = {"depth": depth.astype(np.float32), "phase": phase.reshape(h, w).astype(np.float32),
                         "points": Xl.reshape(h, w, 3)}
        return out

    def truth_depth(self, t: float) -> dict[str, np.ndarray]:
        """{"left": (H, W) float32 z mm in that camera's frame (NaN where no surface), "right": ...}."""
        return {k: v["depth"] for k, v in self.truth_maps(t).items()}


def _vertex_triangles(F: np.ndarray, n_vertices: int):
    """A function giving the triangles incident to any of the given vertex indices."""
    flat = F.reshape(-1)
    order = np.argsort(flat, kind="stable")
    starts = np.searchsorted(flat[order], np.arange(n_vertices + 1))
    tri_of = order // 3

    def ring(vertices: np.ndarray) -> np.ndarray:
        return np.concatenate([tri_of[starts[v]:starts[v + 1]] for v in vertices])

    return ring


def refine(mesh: Mesh, levels: int) -> Mesh:
    """``mesh`` with every triangle split in four ``levels`` times at edge midpoints (same surface)."""
    if levels <= 0:
        return mesh
    v, f = mesh.vertices, mesh.faces
    uv = mesh.uv.astype(np.float64)
    n = mesh.vertex_normals().astype(np.float64)
    for _ in range(levels):
        v2, f2 = midpoint_subdivide(v, f)
        uv, _ = midpoint_subdivide(uv, f)
        n, _ = midpoint_subdivide(n, f)
        v, f = v2, f2
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    return Mesh(v, f, uv, mesh.texture, n.astype(np.float32))


def _ray_triangle_depth(d: np.ndarray, tri: np.ndarray, plane_only: bool = False, eps: float = 1e-3) -> np.ndarray:
    """Ray parameter s with the hit at ``s * d`` for rays from the origin along d (N, 3) and triangles
    (N, 3, 3); NaN where the ray misses (unless ``plane_only``: the triangle's plane).

    ``eps`` (barycentric) accepts rays grazing past an edge: the rasteriser gives each pixel the
    triangle covering its centre in float32, and the neighbour across that edge may be a sliver
    covering no pixel centre at all; its plane is then the surface to within eps x edge length."""
    out = np.full(len(d), np.nan)
    for lo in range(0, len(d), 400_000):
        sl = slice(lo, lo + 400_000)
        A, B, C = tri[sl, 0], tri[sl, 1], tri[sl, 2]
        dd = d[sl]
        e1, e2 = B - A, C - A
        pvec = np.cross(dd, e2)
        det = np.einsum("ij,ij->i", e1, pvec)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / det
            tvec = -A
            uu = np.einsum("ij,ij->i", tvec, pvec) * inv
            qvec = np.cross(tvec, e1)
            vv = np.einsum("ij,ij->i", dd, qvec) * inv
            s = np.einsum("ij,ij->i", e2, qvec) * inv
        ok = np.isfinite(s) & (s > 0)
        if not plane_only:
            ok &= (uu >= -eps) & (vv >= -eps) & (uu + vv <= 1 + eps)
        out[sl] = np.where(ok, s, np.nan)
    return out
