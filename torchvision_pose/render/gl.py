"""The OpenGL backend: ``moderngl`` on a headless EGL context (GPU driver or Mesa llvmpipe).

One pass draws the table and the objects into three attachments at once: shaded colour
(``RGBA8``), and a two-channel float target holding the camera-frame depth ``z`` (interpolated
perspective-correctly as a varying, so it is exact metric depth, not the non-linear depth buffer)
and the instance id. Silhouettes (each object alone) are drawn afterwards into a separate
framebuffer, each on the window it can cover, with the principal point shifted so the window
may extend outside the image.

The projection is :func:`~torchvision_pose.render.backends.projection_from_K`: OpenCV's camera
frame is used as is (no flip to GL's ``-z``) and pixel centres land on GL pixel centres, so image
row ``j`` is framebuffer row ``j`` and read-backs need no flip.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import trimesh

from torchvision_pose.render.backends import (
    Renderer,
    RenderMesh,
    RenderOutput,
    Silhouette,
    projection_from_K,
    silhouette_window,
)
from torchvision_pose.render.scenes import Scene

__all__ = ["GLRenderer"]

_VERTEX = """
#version 330
uniform mat4 u_proj;
uniform mat4 u_mv;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
in vec2 in_uv;
out vec3 v_pos;
out vec3 v_normal;
out vec3 v_color;
out vec2 v_uv;
void main() {
    vec4 p = u_mv * vec4(in_pos, 1.0);
    v_pos = p.xyz;
    v_normal = mat3(u_mv) * in_normal;
    v_color = in_color;
    v_uv = in_uv;
    gl_Position = u_proj * p;
}
"""

# The same formula as backends.shade (two-sided Blinn-Phong).
_FRAGMENT = """
#version 330
uniform sampler2D u_tex;
uniform vec3 u_light_dir;
uniform vec3 u_light_color;
uniform float u_ambient;
uniform float u_specular;
uniform float u_shininess;
uniform float u_instance;
in vec3 v_pos;
in vec3 v_normal;
in vec3 v_color;
in vec2 v_uv;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_depth_id;
void main() {
    vec3 n = normalize(v_normal);
    vec3 view = normalize(-v_pos);
    if (dot(n, view) < 0.0) n = -n;
    vec3 albedo = v_color * texture(u_tex, vec2(v_uv.x, 1.0 - v_uv.y)).rgb;
    float diff = max(dot(n, u_light_dir), 0.0);
    vec3 h = normalize(u_light_dir + view);
    float spec = u_specular * pow(max(dot(n, h), 0.0), u_shininess);
    vec3 c = albedo * (u_ambient + (1.0 - u_ambient) * diff) * u_light_color + spec * u_light_color;
    f_color = vec4(c, 1.0);
    f_depth_id = vec2(v_pos.z, u_instance);
}
"""

_SIL_VERTEX = """
#version 330
uniform mat4 u_proj;
uniform mat4 u_mv;
in vec3 in_pos;
out float v_z;
void main() {
    vec4 p = u_mv * vec4(in_pos, 1.0);
    v_z = p.z;
    gl_Position = u_proj * p;
}
"""

_SIL_FRAGMENT = """
#version 330
in float v_z;
layout(location = 0) out float f_z;
void main() { f_z = v_z; }
"""


def _mat(M: np.ndarray) -> bytes:
    # moderngl takes matrices column-major
    return np.ascontiguousarray(M.T, dtype=np.float32).tobytes()


def _mv(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = t
    return M


class GLRenderer(Renderer):
    """Render scenes with OpenGL 3.3 on a headless EGL context.

    Args:
        meshes: the objects (``RenderMesh`` or ``trimesh.Trimesh`` in metres).

    Raises:
        Exception: whatever ``moderngl`` raises when no EGL context can be created (see
            :func:`~torchvision_pose.render.backends.create_renderer` for the fallback).

    Example:
        >>> import trimesh
        >>> r = GLRenderer([trimesh.creation.box((0.1, 0.1, 0.1))])   # doctest: +SKIP
        >>> r.name                                                     # doctest: +SKIP
        'gl'
    """

    name = "gl"

    def __init__(self, meshes: Sequence[RenderMesh | trimesh.Trimesh]) -> None:
        super().__init__(meshes)
        # torchvision's ops import triton, whose bundled LLVM crashes the process (SIGSEGV) when it
        # is loaded after Mesa's (the EGL context loads llvmpipe); loaded first, both coexist.
        import torchvision.ops  # noqa: F401
        import moderngl

        self._mgl = moderngl
        self.ctx = moderngl.create_standalone_context(backend="egl", require=330)
        try:
            self._setup()
        except Exception:
            self.close()  # a shader or texture the driver refuses must not leave its context behind
            raise

    def _setup(self) -> None:
        self.prog = self.ctx.program(vertex_shader=_VERTEX, fragment_shader=_FRAGMENT)
        self.sil_prog = self.ctx.program(vertex_shader=_SIL_VERTEX, fragment_shader=_SIL_FRAGMENT)
        self.prog["u_tex"].value = 0
        self._white = self.ctx.texture((1, 1), 3, bytes([255, 255, 255]))
        self._objects = [self._upload(m) for m in self.meshes]
        self._plane_vbo = self.ctx.buffer(reserve=6 * 11 * 4)
        self._plane_vao = self.ctx.vertex_array(
            self.prog, [(self._plane_vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")]
        )
        self._plane_tex = None
        self._fbo = None
        self._fbo_size = None
        self._sil_fbo = None
        self._sil_size = None

    def _upload(self, m: RenderMesh):
        data = np.concatenate(
            [m.positions.reshape(-1, 3), m.normals.reshape(-1, 3), m.colors.reshape(-1, 3), m.uvs.reshape(-1, 2)],
            axis=1,
        ).astype(np.float32)
        vbo = self.ctx.buffer(data.tobytes())
        vao = self.ctx.vertex_array(self.prog, [(vbo, "3f 3f 3f 2f", "in_pos", "in_normal", "in_color", "in_uv")])
        sil_vao = self.ctx.vertex_array(self.sil_prog, [(vbo, "3f 32x", "in_pos")])
        tex = self._white
        if m.texture is not None:
            tex = self._texture(m.texture)
        return vbo, vao, sil_vao, tex

    def _texture(self, image: np.ndarray):
        img = np.ascontiguousarray(image, dtype=np.uint8)
        tex = self.ctx.texture((img.shape[1], img.shape[0]), 3, img.tobytes(), alignment=1)
        tex.build_mipmaps()
        tex.filter = (self._mgl.LINEAR_MIPMAP_LINEAR, self._mgl.LINEAR)
        return tex

    @staticmethod
    def _release_framebuffer(fbo) -> None:
        # moderngl's Framebuffer.release() leaves its renderbuffers allocated: release them too.
        attachments = [*fbo.color_attachments, fbo.depth_attachment]
        fbo.release()
        for attachment in attachments:
            if attachment is not None:
                attachment.release()

    def _scene_fbo(self, W: int, H: int):
        if self._fbo_size != (W, H):
            if self._fbo is not None:
                self._release_framebuffer(self._fbo)
            self._fbo = self.ctx.framebuffer(
                color_attachments=[self.ctx.renderbuffer((W, H), 4), self.ctx.renderbuffer((W, H), 2, dtype="f4")],
                depth_attachment=self.ctx.depth_renderbuffer((W, H)),
            )
            self._fbo_size = (W, H)
        return self._fbo

    def _silhouette_fbo(self, W: int, H: int):
        size = (3 * W, 3 * H)
        if self._sil_size != size:
            if self._sil_fbo is not None:
                self._release_framebuffer(self._sil_fbo)
            self._sil_fbo = self.ctx.framebuffer(
                color_attachments=[self.ctx.renderbuffer(size, 1, dtype="f4")],
                depth_attachment=self.ctx.depth_renderbuffer(size),
            )
            self._sil_size = size
        return self._sil_fbo

    def _set_plane(self, plane) -> None:
        s = plane.half_size
        corners = np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, -s, 0], [s, s, 0], [-s, s, 0]], float)
        X = corners @ plane.R_p2c.T + plane.t_p2c
        n = np.broadcast_to(plane.R_p2c[:, 2], X.shape)
        data = np.concatenate(
            [X, n, np.ones_like(X), corners[:, :2] / plane.texture_size], axis=1
        ).astype(np.float32)
        self._plane_vbo.write(data.tobytes())
        tex = plane.texture
        if self._plane_tex is None or self._plane_tex.size != (tex.shape[1], tex.shape[0]):
            if self._plane_tex is not None:
                self._plane_tex.release()
            self._plane_tex = self._texture(tex)
        else:
            self._plane_tex.write(np.ascontiguousarray(tex, dtype=np.uint8).tobytes(), alignment=1)
            self._plane_tex.build_mipmaps()

    def render(self, scene: Scene, *, silhouettes: bool = False) -> RenderOutput:
        if getattr(self, "ctx", None) is None:
            raise RuntimeError("this GLRenderer is closed (its GL context was released): create another")
        self._check_scene(scene)
        mgl = self._mgl
        W, H, K = scene.width, scene.height, np.asarray(scene.K, np.float64)
        ctx = self.ctx
        fbo = self._scene_fbo(W, H)
        fbo.use()
        ctx.viewport = (0, 0, W, H)
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0)
        ctx.enable(mgl.DEPTH_TEST)
        ctx.disable(mgl.CULL_FACE)
        prog = self.prog
        prog["u_proj"].write(_mat(projection_from_K(K, W, H)))
        light = scene.light
        L = np.asarray(light.direction_c, np.float64)
        prog["u_light_dir"].value = tuple(float(x) for x in L / np.linalg.norm(L))
        prog["u_light_color"].value = tuple(float(x) for x in light.color)
        prog["u_ambient"].value = float(light.ambient)
        prog["u_specular"].value = float(light.specular)
        prog["u_shininess"].value = float(light.shininess)
        if scene.plane is not None:
            self._set_plane(scene.plane)
            prog["u_mv"].write(_mat(np.eye(4)))
            prog["u_instance"].value = 0.0
            self._plane_tex.use(0)
            self._plane_vao.render(mgl.TRIANGLES)
        for k, (mi, R, t) in enumerate(zip(scene.object_indices, scene.R_m2c, scene.t_m2c)):
            _, vao, _, tex = self._objects[int(mi)]
            prog["u_mv"].write(_mat(_mv(R, t)))
            prog["u_instance"].value = float(k + 1)
            tex.use(0)
            vao.render(mgl.TRIANGLES)
        rgb = np.frombuffer(fbo.read(components=3, attachment=0, alignment=1), np.uint8).reshape(H, W, 3)
        dz = np.frombuffer(fbo.read(components=2, attachment=1, dtype="f4"), np.float32).reshape(H, W, 2)
        depth = np.ascontiguousarray(dz[..., 0])
        inst = np.rint(dz[..., 1]).astype(np.int32)
        rgb = np.where((depth > 0)[..., None], rgb, np.asarray(scene.background, np.uint8))

        sils = self._silhouettes(scene) if silhouettes else None
        return RenderOutput(rgb=rgb, depth_m=depth, instance=inst, silhouettes=sils)

    def _silhouettes(self, scene: Scene) -> list[Silhouette]:
        mgl = self._mgl
        W, H, K = scene.width, scene.height, np.asarray(scene.K, np.float64)
        fbo = self._silhouette_fbo(W, H)
        fbo.use()
        out = []
        for mi, R, t in zip(scene.object_indices, scene.R_m2c, scene.t_m2c):
            x0, y0, x1, y1 = silhouette_window(K, W, H, R, t, self.meshes[int(mi)].bounds, extended=True)
            w, h = x1 - x0, y1 - y0
            if w <= 0 or h <= 0:
                out.append(Silhouette(x0, y0, np.zeros((max(h, 0), max(w, 0)), np.float32)))
                continue
            Kw = K.copy()
            Kw[0, 2] -= x0
            Kw[1, 2] -= y0
            self.ctx.viewport = (0, 0, w, h)
            fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=(0, 0, w, h))
            self.sil_prog["u_proj"].write(_mat(projection_from_K(Kw, w, h)))
            self.sil_prog["u_mv"].write(_mat(_mv(R, t)))
            self._objects[int(mi)][2].render(mgl.TRIANGLES)
            d = np.frombuffer(fbo.read(viewport=(0, 0, w, h), components=1, dtype="f4"), np.float32).reshape(h, w)
            out.append(Silhouette(x0, y0, d.copy()))
        return out

    def close(self) -> None:
        if getattr(self, "ctx", None) is not None:
            self.ctx.release()
            self.ctx = None

    def __del__(self) -> None:  # a renderer dropped without close() gives its context back
        try:
            self.close()
        except Exception:  # interpreter shutdown: the GL library may be gone already
            pass
