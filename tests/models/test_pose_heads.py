"""Tests of torchvision_pose/models/pose_heads.py: the pose head and the predictors."""

import pytest
import torch

from torchvision_pose.models import BoxOnlyPosePredictor, ConstantPosePredictor, PoseHead, PosePredictor
from torchvision_pose.ops import NonLocalBlock2d, PoseCoder, roi_rotation


def small_head(**kwargs) -> PoseHead:
    options = dict(non_local_channels=8, conv_channels=16, representation_size=32)
    options.update(kwargs)
    return PoseHead(16, 14, **options)


class TestPoseHead:
    def test_smoke(self):
        head = small_head()
        out = head(torch.randn(3, 16, 14, 14))
        assert out.shape == (3, 32)
        assert head.out_channels == 32
        assert (out >= 0).all()  # ReLU output

    @pytest.mark.parametrize("resolution, num_convs", [(14, 2), (7, 2), (14, 1), (14, 0), (9, 3)])
    def test_resolutions(self, resolution, num_convs):
        head = PoseHead(16, resolution, non_local_channels=8, conv_channels=16, num_convs=num_convs, representation_size=8)
        assert head(torch.randn(2, 16, resolution, resolution)).shape == (2, 8)

    def test_non_local_is_one_flag(self):
        with_nl, without = small_head(non_local=True), small_head(non_local=False)
        assert with_nl.has_non_local and isinstance(with_nl.non_local, NonLocalBlock2d)
        assert not without.has_non_local
        assert not any(k.startswith("non_local.") for k in without.state_dict())
        assert any(k.startswith("non_local.") for k in with_nl.state_dict())

    def test_non_local_is_identity_at_init(self):
        # With the same conv/FC weights, a fresh non-local block changes nothing: it can be added
        # to a trained head (the paper's ablation differs only by training).
        torch.manual_seed(0)
        with_nl, without = small_head(non_local=True), small_head(non_local=False)
        without.load_state_dict({k: v for k, v in with_nl.state_dict().items() if not k.startswith("non_local.")})
        x = torch.randn(4, 16, 14, 14)
        with_nl.eval(), without.eval()
        torch.testing.assert_close(with_nl(x), without(x))

    def test_non_local_scale_reaches_the_block(self):
        assert small_head(non_local_scale=True).non_local.use_scale
        assert not small_head().non_local.use_scale
        with pytest.raises(ValueError, match="non_local_scale=True needs the non-local block"):
            small_head(non_local=False, non_local_scale=True)
        with pytest.raises(ValueError, match="non_local_scale=True applies to the softmax modes, instead got "
                                             "non_local_mode='dot_product'"):
            small_head(non_local_mode="dot_product", non_local_scale=True)

    @pytest.mark.parametrize("option, value", [("non_local_sub_sample", True), ("non_local_mode", "gaussian"),
                                               ("non_local_bn", False)])
    def test_the_blocks_options_are_never_dropped(self, option, value):
        # Each configures the non-local block: without the block it would be silently lost.
        with pytest.raises(ValueError, match=rf"{option}={value!r} configures the non-local block, instead got "
                                             r"non_local=False"):
            small_head(non_local=False, **{option: value})
        assert not small_head(non_local=False).has_non_local  # the defaults are fine

    def test_non_local_bn_makes_a_roi_depend_on_its_batch_mates(self):
        # In training, the default block's batch norm takes its statistics over the RoIs of the
        # batch; without it (non_local_bn=False) a RoI's features are its own.
        torch.manual_seed(0)
        x, others = torch.randn(1, 16, 14, 14), torch.randn(2, 5, 16, 14, 14)
        for bn, depends in ((True, True), (False, False)):
            head = small_head(non_local_bn=bn).train()
            last = list(head.non_local.W.parameters())[-2]  # the norm's gamma, or (no norm) the conv weight
            torch.nn.init.normal_(last)  # as after training: the block no longer the identity
            outs = [head(torch.cat([x, o]))[0] for o in others]
            assert (not torch.allclose(outs[0], outs[1], atol=1e-5)) == depends
        assert isinstance(small_head().non_local.W, torch.nn.Sequential)
        assert isinstance(small_head(non_local_bn=False).non_local.W, torch.nn.Conv2d)
        with pytest.raises(ValueError, match="non_local_bn=False configures the non-local block"):
            small_head(non_local=False, non_local_bn=False)

    def test_gradient_reaches_non_local_W(self):
        head = small_head().train()
        head(torch.randn(4, 16, 14, 14)).square().sum().backward()
        w_last = list(head.non_local.W.parameters())[-1]  # the zero-initialised last layer of W
        assert w_last.grad is not None and w_last.grad.abs().sum() > 0

    def test_empty_batch(self):
        head = small_head().train()
        x = torch.randn(0, 16, 14, 14, requires_grad=True)
        out = head(x)
        assert out.shape == (0, 32)
        out.sum().backward()

    def test_input_of_another_resolution(self):
        with pytest.raises(ValueError, match=r"PoseHead input must have shape \(R, C, 14, 14\) \(its resolution\), "
                                             r"instead got \(2, 16, 14, 7\)"):
            small_head()(torch.randn(2, 16, 14, 7))

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (dict(in_channels=0), "in_channels must be a positive int, instead got 0"),
            (dict(resolution=-1), "resolution must be a positive int, instead got -1"),
            (dict(num_convs=-2), "num_convs must be a non-negative int, instead got -2"),
            (dict(representation_size=1.5), "representation_size must be a positive int, instead got 1.5"),
        ],
    )
    def test_bad_arguments(self, kwargs, match):
        options = dict(in_channels=16, resolution=14)
        options.update(kwargs)
        with pytest.raises(ValueError, match=match):
            PoseHead(**options)


class TestPosePredictor:
    @pytest.mark.parametrize("rotation_dim", [4, 6])
    @pytest.mark.parametrize("class_agnostic", [False, True])
    def test_shapes(self, rotation_dim, class_agnostic):
        predictor = PosePredictor(32, 3, rotation_dim=rotation_dim, class_agnostic=class_agnostic)
        rot, trans = predictor(torch.randn(5, 32))
        k = 1 if class_agnostic else 3
        assert rot.shape == (5, k, rotation_dim)
        assert trans.shape == (5, k, 3)

    def test_accepts_pooled_shape(self):
        rot, _ = PosePredictor(32, 2)(torch.randn(5, 32, 1, 1))
        assert rot.shape == (5, 2, 4)

    @pytest.mark.parametrize("repr_, dim", [("quat", 4), ("6d", 6)])
    def test_starts_at_the_box_only_code(self, repr_, dim):
        predictor = PosePredictor(32, 3, rotation_dim=dim)
        rot, trans = predictor(torch.rand(7, 32))
        box_rot, box_trans = PoseCoder(repr_).box_only_code(7)
        torch.testing.assert_close(rot, box_rot[:, None].expand_as(rot), atol=0.02, rtol=0)
        torch.testing.assert_close(trans, box_trans[:, None].expand_as(trans), atol=0.02, rtol=0)

    def test_gradients(self):
        predictor = PosePredictor(32, 3)
        rot, trans = predictor(torch.randn(5, 32))
        (rot.sum() + trans.sum()).backward()
        assert predictor.rot_pred.weight.grad.abs().sum() > 0
        assert predictor.trans_pred.weight.grad.abs().sum() > 0

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (dict(rotation_dim=3), "rotation_dim must be 4 \\(quaternion\\) or 6 \\(6D\\), instead got 3"),
            (dict(num_classes=0), "num_classes must be a positive int, instead got 0"),
        ],
    )
    def test_bad_arguments(self, kwargs, match):
        options = dict(in_channels=8, num_classes=2)
        options.update(kwargs)
        with pytest.raises(ValueError, match=match):
            PosePredictor(**options)


class TestBoxOnlyPosePredictor:
    @pytest.mark.parametrize("repr_", ["quat", "6d"])
    def test_outputs_the_box_only_code(self, repr_):
        coder = PoseCoder(repr_)
        predictor = BoxOnlyPosePredictor(coder.rotation_dim)
        rot, trans = predictor(torch.randn(3, 10))
        box_rot, box_trans = coder.box_only_code(3)
        assert rot.shape == (3, 1, coder.rotation_dim) and trans.shape == (3, 1, 3)
        assert torch.equal(rot[:, 0], box_rot) and torch.equal(trans[:, 0], box_trans)
        assert torch.equal(trans, torch.zeros_like(trans))
        assert not list(predictor.parameters())

    def test_decodes_to_the_roi_camera(self):
        # The box-only pose: R_m2c = R_roi, centre on the RoI ray at the prior depth.
        K = torch.tensor([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
        boxes = torch.tensor([[100.0, 50.0, 180.0, 150.0], [300.0, 200.0, 340.0, 280.0]])
        rot, trans = BoxOnlyPosePredictor()(torch.zeros(2, 1))
        ref = torch.tensor([0.1, 0.2])
        R, t = PoseCoder().decode(rot[:, 0], trans[:, 0], boxes, K, ref)
        torch.testing.assert_close(R, roi_rotation(K, boxes))
        ray = torch.linalg.solve(K, torch.cat([0.5 * (boxes[:, :2] + boxes[:, 2:]), torch.ones(2, 1)], 1).T).T
        torch.testing.assert_close(t / t[:, 2:], ray / ray[:, 2:])

    def test_dtype_follows_input(self):
        rot, trans = BoxOnlyPosePredictor()(torch.zeros(2, 4, dtype=torch.float64))
        assert rot.dtype == trans.dtype == torch.float64


class TestConstantPosePredictor:
    def test_outputs_its_codes_per_class(self):
        rot = torch.tensor([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.5, 0.5, 0.5, 0.5]])
        trans = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.2, 0.3], [-0.1, 0.0, 0.5]])
        predictor = ConstantPosePredictor(rot, trans)
        r, t = predictor(torch.randn(5, 7))
        assert r.shape == (5, 3, 4) and t.shape == (5, 3, 3)
        assert torch.equal(r, rot.expand(5, 3, 4)) and torch.equal(t, trans.expand(5, 3, 3))
        assert predictor.rotation_dim == 4 and predictor.num_outputs == 3 and not predictor.class_agnostic
        assert not list(predictor.parameters())
        assert set(predictor.state_dict()) == {"rot_codes", "trans_codes"}
        rot[0, 0] = 7.0  # the predictor keeps its own copy
        assert predictor.rot_codes[0, 0] == 1.0

    def test_6d_and_dtype(self):
        rot = torch.tensor([[1.0, 0.0, 0.0, 0.0, 1.0, 0.0]] * 2)
        r, t = ConstantPosePredictor(rot, torch.zeros(2, 3))(torch.zeros(1, 2, dtype=torch.float64))
        assert r.shape == (1, 2, 6) and r.dtype == t.dtype == torch.float64

    @pytest.mark.parametrize(
        "rot, trans, match",
        [
            (torch.ones(2, 5), torch.zeros(2, 3), r"rot_codes must have shape \(K, 4\) or \(K, 6\), instead got \(2, 5\)"),
            (torch.ones(2, 4), torch.zeros(3, 3), r"trans_codes must have shape \(2, 3\), instead got \(3, 3\)"),
            (torch.ones(2, 4), torch.full((2, 3), float("nan")), "trans_codes must be finite, instead got 6 "
                                                                 "non-finite values"),
            # Row 0 (the background) is never used; every other row must decode to a rotation.
            (torch.tensor([[0.0] * 4, [1.0, 0, 0, 0], [0.0] * 4]), torch.zeros(3, 3),
             r"rot_codes must be a non-zero quaternion .* in every row, instead got \[0.0, 0.0, 0.0, 0.0\] at index 2"),
            (torch.tensor([[1.0, 0, 0, 0, 1, 0], [1.0, 0, 0, 2, 0, 0]]), torch.zeros(2, 3),
             r"rot_codes must be two linearly independent columns .* at index 1"),
        ],
    )
    def test_bad_input(self, rot, trans, match):
        with pytest.raises(ValueError, match=match):
            ConstantPosePredictor(rot, trans)
        ConstantPosePredictor(torch.tensor([[0.0] * 4, [1.0, 0, 0, 0]]), torch.zeros(2, 3))  # row 0 unchecked

    def test_a_single_row_is_the_background_alone(self):
        # Row 0 is never used: one row would give every RoI the background's code.
        with pytest.raises(ValueError, match=r"rot_codes must have a row per label, the background's \(row 0, never "
                                             r"used\) and one per object: at least 2 rows, instead got 1"):
            ConstantPosePredictor(torch.zeros(1, 6), torch.zeros(1, 3))

    def test_integer_codes_are_a_type_error(self):
        with pytest.raises(TypeError, match="rot_codes must be a floating-point tensor, instead got dtype torch.int64"):
            ConstantPosePredictor(torch.ones(2, 4, dtype=torch.long), torch.zeros(2, 3))


@pytest.mark.filterwarnings("ignore::torch.jit.TracerWarning", "ignore::DeprecationWarning")
@pytest.mark.parametrize("mode", ["embedded_gaussian", "gaussian", "dot_product"])
def test_onnx_export_runs_on_no_rois(tmp_path, mode):
    # An image without detections gives the pose head 0 RoIs; the exported graph traced on a few
    # RoIs must still run on none (a reshape to (B, C, -1) cannot resolve B = 0 in onnxruntime).
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    torch.manual_seed(0)
    head = small_head(non_local_mode=mode).eval()
    torch.nn.init.normal_(head.non_local.W[1].weight)  # the block no longer the identity
    path = tmp_path / "head.onnx"
    with torch.no_grad():
        torch.onnx.export(head, (torch.randn(3, 16, 14, 14),), str(path), dynamo=False, opset_version=17,
                          input_names=["x"], output_names=["y"], dynamic_axes={"x": {0: "rois"}, "y": {0: "rois"}})
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    for n in (0, 2):
        x = torch.randn(n, 16, 14, 14)
        (y,) = session.run(None, {"x": x.numpy()})
        with torch.no_grad():
            expected = head(x)
        assert y.shape == (n, 32)
        torch.testing.assert_close(torch.from_numpy(y), expected, atol=1e-5, rtol=1e-4)
