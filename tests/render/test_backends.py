import math
import warnings

import cv2
import numpy as np
import pytest
import trimesh

from torchvision_pose.render.backends import (
    RenderMesh,
    Silhouette,
    create_renderer,
    projection_from_K,
    shade,
    silhouette_window,
)
from torchvision_pose.render.raycast import RaycastRenderer
from torchvision_pose.render.scenes import Light, Scene, SceneObject, sample_full_scene, sample_tabletop_scene

W, H = 160, 120


def _scene(K, meshes_idx, R, t, background=None, plane=None):
    return Scene(
        K=K, width=W, height=H, object_indices=np.asarray(meshes_idx), R_m2c=np.asarray(R, float),
        t_m2c=np.asarray(t, float), light=Light(np.array([0.0, 0.0, -1.0]), np.ones(3), 0.3, 0.0, 8.0),
        background=np.zeros((H, W, 3), np.uint8) if background is None else background, plane=plane,
    )


@pytest.fixture(params=["raycast", "gl"])
def backend(request):
    if request.param == "gl":
        request.getfixturevalue("require_gl")
    return request.param


def _projected_bbox(mesh, R, t, K):
    """[ceil(u_min), ceil(v_min), floor(u_max), floor(v_max)]: the pixel centres a convex hull of
    the projected vertices can cover."""
    uv, _ = cv2.projectPoints(np.asarray(mesh.vertices, float), cv2.Rodrigues(R)[0], np.asarray(t, float), K, None)
    uv = uv.reshape(-1, 2)
    return np.array([math.ceil(uv[:, 0].min()), math.ceil(uv[:, 1].min()),
                     math.floor(uv[:, 0].max()), math.floor(uv[:, 1].max())])


def _mask_bbox(mask):
    ys, xs = np.nonzero(mask)
    return np.array([xs.min(), ys.min(), xs.max(), ys.max()])


class TestProjectionFromK:
    def test_matches_opencv(self):
        rng = np.random.default_rng(0)
        K = np.array([[510.0, 0.0, 301.3], [0.0, 505.0, 250.7], [0.0, 0.0, 1.0]])
        X = np.c_[rng.uniform(-0.3, 0.3, (50, 2)), rng.uniform(0.3, 2.0, 50)]
        clip = np.c_[X, np.ones(50)] @ projection_from_K(K, 640, 480).T
        ndc = clip[:, :3] / clip[:, 3:]
        # GL window coordinates, pixel centre of pixel i at i + 0.5
        win = (ndc[:, :2] + 1) / 2 * [640, 480]
        uv, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, None)
        np.testing.assert_allclose(win - 0.5, uv.reshape(-1, 2), atol=1e-9)
        assert (np.abs(ndc[:, 2]) < 1).all()

    def test_skew(self):
        # cv2.projectPoints has no skew; the closed form K X / z does
        K = np.array([[510.0, 3.0, 301.3], [0.0, 505.0, 250.7], [0.0, 0.0, 1.0]])
        X = np.array([[0.1, -0.2, 1.3], [-0.3, 0.25, 0.7]])
        clip = np.c_[X, np.ones(2)] @ projection_from_K(K, 640, 480).T
        win = (clip[:, :2] / clip[:, 3:] + 1) / 2 * [640, 480]
        uvw = X @ K.T
        np.testing.assert_allclose(win - 0.5, uvw[:, :2] / uvw[:, 2:], atol=1e-9)

    def test_convention_row_zero_is_top(self):
        # a point above the principal point (y < 0, image row < cy) lands on a lower GL row: image
        # row j is framebuffer row j, no flip
        K = np.array([[100.0, 0, 20.0], [0, 100.0, 15.0], [0, 0, 1]])
        clip = projection_from_K(K, 40, 30) @ np.array([0.0, -0.1, 1.0, 1.0])
        row = ((clip[1] / clip[3]) + 1) / 2 * 30 - 0.5
        assert row == pytest.approx(5.0)


class TestRenderMesh:
    def test_vertex_colors(self):
        m = trimesh.creation.box((0.1, 0.1, 0.1))
        m.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(m.vertices), 1))
        rm = RenderMesh.from_trimesh(m)
        np.testing.assert_allclose(rm.colors, np.broadcast_to([1.0, 0, 0], rm.colors.shape))
        # a box keeps crisp face normals
        np.testing.assert_allclose(rm.normals, np.repeat(m.face_normals[:, None], 3, 1), atol=1e-6)

    def test_smooth_cylinder_normals(self, demo):
        m = demo[0][5]  # the can: radial vertex normals on its side
        rm = RenderMesh.from_trimesh(m)
        side = np.abs(m.face_normals[:, 2]) < 0.1
        # on the side the corners of one face have different (smooth) normals
        assert np.abs(rm.normals[side, 0] - rm.normals[side, 1]).max() > 0.05

    def test_texture(self):
        img = np.zeros((4, 4, 3), np.uint8)
        m = _textured_quad(img)
        rm = RenderMesh.from_trimesh(m)
        assert rm.texture.shape == (4, 4, 3) and rm.uvs.shape == (2, 3, 2)


def _textured_quad(image):
    # a 0.2 m square in the z = 0 plane, u along x, v along -y: the image's top row is at y < 0,
    # i.e. at the top of a camera image looking down +z
    from PIL import Image

    v = np.array([[-0.1, 0.1, 0], [0.1, 0.1, 0], [0.1, -0.1, 0], [-0.1, -0.1, 0]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    m = trimesh.Trimesh(v, f, process=False)
    m.visual = trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(image))
    return m


class TestRender:
    def test_metric_depth(self, backend, K_small):
        box = trimesh.creation.box((0.1, 0.1, 0.1))
        out = create_renderer([box], backend).render(_scene(K_small, [0], [np.eye(3)], [[0, 0, 0.5]]))
        # the front face is at z = 0.45 whatever the pixel
        assert out.depth_m[60, 80] == pytest.approx(0.45, abs=1e-6)
        assert out.depth_m[0, 0] == 0 and out.instance[0, 0] == 0 and out.instance[60, 80] == 1
        np.testing.assert_array_equal(out.rgb[0, 0], [0, 0, 0])

    def test_texture_orientation(self, backend, K_small):
        img = np.zeros((8, 8, 3), np.uint8)
        img[:4] = [255, 0, 0]  # top half red
        img[4:] = [0, 0, 255]  # bottom half blue
        out = create_renderer([_textured_quad(img)], backend).render(_scene(K_small, [0], [np.eye(3)], [[0, 0, 0.5]]))
        top, bottom = out.rgb[30, 80].astype(int), out.rgb[90, 80].astype(int)
        assert top[0] > 100 and top[2] < 30, top
        assert bottom[2] > 100 and bottom[0] < 30, bottom

    def test_mask_bbox_matches_projection(self, backend, demo, K_small):
        meshes, objects = demo
        r = create_renderer(meshes, backend)
        rng = np.random.default_rng(3)
        for i in range(len(meshes)):
            scene = sample_full_scene(rng, [objects[i]], K_small, W, H, num_objects=1, object_scale=(0.3, 0.5))
            scene.object_indices[:] = i
            out = r.render(scene)
            expected = _projected_bbox(meshes[i], scene.R_m2c[0], scene.t_m2c[0], K_small)
            assert expected[0] >= 0 and expected[2] < W and expected[1] >= 0 and expected[3] < H
            np.testing.assert_allclose(_mask_bbox(out.instance == 1), expected, atol=1)

    def test_silhouette_outside_image(self, backend, demo, K_small):
        meshes, _ = demo
        # the can half out of the left edge
        R = cv2.Rodrigues(np.array([0.3, 0.2, 0.1]))[0]
        t = np.array([-0.2, 0.0, 0.5])
        out = create_renderer(meshes, backend).render(_scene(K_small, [5], [R], [t]), silhouettes=True)
        sil = out.silhouettes[0]
        assert isinstance(sil, Silhouette) and sil.x0 < 0
        ys, xs = np.nonzero(sil.depth_m > 0)
        expected = _projected_bbox(meshes[5], R, t, K_small)
        assert expected[0] < 0 < expected[2]
        np.testing.assert_allclose([xs.min() + sil.x0, ys.min() + sil.y0, xs.max() + sil.x0, ys.max() + sil.y0],
                                   expected, atol=1)
        in_img = sil.in_image(W, H)
        np.testing.assert_array_equal(in_img > 0, out.instance == 1)  # alone in the scene
        assert (sil.depth_m > 0).sum() > (in_img > 0).sum()

    def test_silhouette_ignores_occlusion(self, backend, K_small):
        box = trimesh.creation.box((0.1, 0.1, 0.1))
        scene = _scene(K_small, [0, 0], [np.eye(3)] * 2, [[0, 0, 0.5], [0, 0, 0.3]])
        out = create_renderer([box], backend).render(scene, silhouettes=True)
        far = out.silhouettes[0].in_image(W, H)
        assert (far > 0).sum() > 0 and not (out.instance == 1).any()  # hidden behind the near box
        assert far[60, 80] == pytest.approx(0.45, abs=1e-6)


class TestBackendsAgree:
    @pytest.mark.parametrize("sampler", [sample_tabletop_scene, sample_full_scene])
    def test_same_masks_and_depth(self, require_gl, demo, K_small, sampler):
        meshes, objects = demo
        gl = create_renderer(meshes, "gl")
        rc = create_renderer(meshes, "raycast")
        rng = np.random.default_rng(7)
        for _ in range(3):
            scene = sampler(rng, objects, K_small, W, H, num_objects=4)
            a = gl.render(scene, silhouettes=True)
            b = rc.render(scene, silhouettes=True)
            assert (a.instance == b.instance).mean() >= 0.99
            both = (a.depth_m > 0) & (b.depth_m > 0)
            assert ((a.depth_m > 0) == (b.depth_m > 0)).mean() >= 0.99
            close = np.abs(a.depth_m - b.depth_m)[both] <= 1e-3
            assert close.mean() >= 0.999  # misses: pixel centres exactly on an inner depth edge
            for sa, sb in zip(a.silhouettes, b.silhouettes):
                assert (sa.x0, sa.y0, sa.depth_m.shape) == (sb.x0, sb.y0, sb.depth_m.shape)
                assert ((sa.depth_m > 0) == (sb.depth_m > 0)).mean() >= 0.99

    def test_same_shading(self, require_gl, K_small):
        # plain colours (texture filtering differs by design: GL minifies with mipmaps, the ray
        # caster samples the full-size texture), random lights: the same Blinn-Phong model
        meshes = [trimesh.creation.box((0.08, 0.05, 0.1)), trimesh.creation.icosphere(3, 0.05)]
        for m, c in zip(meshes, ([200, 60, 30, 255], [40, 160, 220, 255])):
            m.visual.vertex_colors = np.tile(c, (len(m.vertices), 1))
        objects = [SceneObject.from_mesh(m) for m in meshes]
        gl, rc = create_renderer(meshes, "gl"), create_renderer(meshes, "raycast")
        rng = np.random.default_rng(0)
        for _ in range(3):
            scene = sample_full_scene(rng, objects, K_small, W, H, num_objects=2, object_scale=(0.3, 0.5))
            a, b = gl.render(scene), rc.render(scene)
            same = (a.instance > 0) & (a.instance == b.instance)
            diff = np.abs(a.rgb[same].astype(int) - b.rgb[same].astype(int))
            assert np.percentile(diff, 99) <= 3


class TestCreateRenderer:
    def test_unknown_backend(self):
        with pytest.raises(ValueError, match="backend must be one of"):
            create_renderer([trimesh.creation.box()], "vulkan")

    def test_auto_falls_back_with_warning(self, monkeypatch):
        import torchvision_pose.render.gl as gl

        def broken(*args, **kwargs):
            raise RuntimeError("no EGL display")

        monkeypatch.setattr(gl, "GLRenderer", broken)
        with pytest.warns(RuntimeWarning, match="falling back to the Embree ray caster"):
            r = create_renderer([trimesh.creation.box()], "auto")
        assert isinstance(r, RaycastRenderer)
        with pytest.raises(RuntimeError, match="backend='gl' needs moderngl"):
            create_renderer([trimesh.creation.box()], "gl")

    def test_auto_prefers_gl(self, require_gl):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert create_renderer([trimesh.creation.box()], "auto").name == "gl"

    def test_a_scene_the_backends_would_read_otherwise_is_refused(self, K_small):
        r = create_renderer([trimesh.creation.box((0.05, 0.05, 0.05))], "raycast")
        ok = dict(meshes_idx=[0, 0], R=[np.eye(3)] * 2, t=[[0, 0, 0.5], [0.05, 0, 0.6]])
        r.render(_scene(K_small, **ok))
        bad_K = K_small.copy()
        bad_K[2, 2] = 2.0  # GL reads fx, s, cx, fy, cy only; the ray caster inverts all of K
        with pytest.raises(ValueError, match=r"scene.K must have last row \[0, 0, 1\], instead got \[0.0, 0.0, 2.0\]"):
            r.render(_scene(bad_K, **ok))
        with pytest.raises(ValueError, match=r"scene.K must have shape \(3, 3\), instead got \(1, 3, 3\)"):
            r.render(_scene(K_small[None], **ok))
        with pytest.raises(ValueError, match=r"scene.R_m2c must have shape \(2, 3, 3\) \(2 objects, an image of "
                                             r"160x120\), instead got \(1, 3, 3\)"):
            r.render(_scene(K_small, [0, 0], [np.eye(3)], ok["t"]))
        with pytest.raises(ValueError, match=r"scene.background must have shape \(120, 160, 3\)"):
            r.render(_scene(K_small, **ok, background=np.zeros((10, 10, 3), np.uint8)))

    def test_light_directions_are_unit_in_both_backends(self):
        # GL normalized the direction, the ray caster did not: a length-2 direction doubled its diffuse term.
        n = np.array([[0.0, 0.0, -1.0]])
        p = np.array([[0.0, 0.0, 0.5]])
        albedo = np.full((1, 3), 0.5)
        unit = shade(albedo, n, p, Light(np.array([0.0, 0.6, -0.8]), np.ones(3)))
        twice = shade(albedo, n, p, Light(np.array([0.0, 1.2, -1.6]), np.ones(3)))
        np.testing.assert_array_equal(unit, twice)
        with pytest.raises(ValueError, match=r"Light.direction_c must be a finite non-zero 3-vector"):
            Light(np.zeros(3), np.ones(3))
        with pytest.raises(ValueError, match=r"Light.color must be 3 finite intensities >= 0"):
            Light(np.array([0.0, 0.0, -1.0]), np.array([1.0, -1.0, 1.0]))

    def test_far_texture_repeats_sample_the_same_texels(self):
        from torchvision_pose.render.raycast import _sample_texture

        texture = (np.random.default_rng(0).random((64, 64, 3)) * 255).astype(np.uint8)
        near = _sample_texture(texture, np.array([[0.3, 0.5], [0.7, 0.2]]))
        for shift in (600.0, 6000.0, 60000.0, -600.0):
            np.testing.assert_array_equal(_sample_texture(texture, np.array([[0.3 + shift, 0.5], [0.7, 0.2 - shift]])),
                                          near, err_msg=str(shift))

    def test_bad_meshes_are_not_taken_for_a_missing_gl(self):
        # Converted before the GL attempt: the error names the meshes, not EGL.
        for backend in ("gl", "auto", "raycast"):
            with pytest.raises(ValueError, match=r"meshes must hold at least one mesh"):
                create_renderer([], backend)

    def test_bad_object_index(self, K_small):
        r = create_renderer([trimesh.creation.box()], "raycast")
        with pytest.raises(ValueError, match="object_indices"):
            r.render(_scene(K_small, [3], [np.eye(3)], [[0, 0, 1.0]]))

    def test_window_clipped_to_canvas(self, K_small):
        b = np.array([[-0.05] * 3, [0.05] * 3])
        assert silhouette_window(K_small, W, H, np.eye(3), np.array([0, 0, 0.5]), b, extended=False)[:2] == (56, 36)
        x0, y0, x1, y1 = silhouette_window(K_small, W, H, np.eye(3), np.array([-5.0, 0, 0.5]), b, extended=True)
        assert x0 >= -W and x1 <= 2 * W


def test_the_gl_renderer_releases_what_it_replaces_and_refuses_to_render_closed(require_gl, K_small):
    import moderngl

    r = create_renderer([trimesh.creation.box((0.05, 0.05, 0.05))], "gl")
    scene = _scene(K_small, [0], [np.eye(3)], [[0, 0, 0.5]])
    r.render(scene, silhouettes=True)
    old = [*r._fbo.color_attachments, r._fbo.depth_attachment, *r._sil_fbo.color_attachments,
           r._sil_fbo.depth_attachment]
    small = K_small.copy()
    small[:2] /= 2
    r.render(Scene(K=small, width=W // 2, height=H // 2, object_indices=scene.object_indices, R_m2c=scene.R_m2c,
                   t_m2c=scene.t_m2c, light=scene.light, background=np.zeros((H // 2, W // 2, 3), np.uint8)),
             silhouettes=True)
    # A new size: the old framebuffers' renderbuffers are released with them (moderngl leaves them).
    assert all(isinstance(a.mglo, moderngl.InvalidObject) for a in old)
    r.close()
    with pytest.raises(RuntimeError, match="this GLRenderer is closed"):
        r.render(scene)


def test_torchvision_ops_import_after_a_gl_renderer_does_not_crash(require_gl):
    # triton (imported by torchvision.ops) crashes the process when its LLVM loads after Mesa's,
    # which the EGL context brings in: a fresh process renders first, then imports torchvision's
    # ops, as a user script that renders its training data and then trains would.
    import subprocess
    import sys

    code = ("import trimesh\n"
            "from torchvision_pose.render.gl import GLRenderer\n"
            "GLRenderer([trimesh.creation.box((0.1, 0.1, 0.1))])\n"
            "import torchvision.ops\n"
            "print('ok')\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", (proc.returncode, proc.stderr[-2000:])
