"""The compiled few-channel CPU convolution (nets/native.py) against XLA's own convolution
and a NumPy re-derivation; its fallbacks and errors; the networks and exports using it."""

import concurrent.futures
import logging

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from asymloc_jax.nets import native

DN = ("NHWC", "HWIO", "NHWC")


def lax_conv(x, w, stride, pad):
    return jax.lax.conv_general_dilated(x, w, stride, pad, dimension_numbers=DN)


def _kernel_or_skip():
    ok, why = native.available()
    if not ok:
        pytest.skip(f"native kernel unavailable here: {why}")


def numpy_conv(x, w, stride, pad):
    """Direct definition: y[n, i, j, o] = sum x_pad[n, i*s + dy, j*s + dx, c] w[dy, dx, c, o]."""
    (pt, pb), (pl, pr) = pad
    xp = np.pad(x, ((0, 0), (pt, pb), (pl, pr), (0, 0))).astype(np.float64)
    kh, kw, _, cout = w.shape
    ho = (xp.shape[1] - kh) // stride[0] + 1
    wo = (xp.shape[2] - kw) // stride[1] + 1
    y = np.zeros((x.shape[0], ho, wo, cout))
    for dy in range(kh):
        for dx in range(kw):
            sl = xp[:, dy:dy + (ho - 1) * stride[0] + 1:stride[0],
                    dx:dx + (wo - 1) * stride[1] + 1:stride[1]]
            y += np.einsum("nhwc,co->nhwo", sl, w[dy, dx])
    return y


@pytest.mark.parametrize("cin,cout,k,stride,pad,hw", [
    (1, 8, 3, (1, 1), ((1, 1), (1, 1)), (13, 18)),
    (4, 8, 3, (2, 2), ((1, 1), (1, 1)), (16, 22)),
    (8, 8, 3, (1, 1), ((1, 1), (1, 1)), (11, 29)),   # XFeat's block1_2, one ragged block
    (8, 24, 3, (2, 2), ((1, 1), (1, 1)), (15, 17)),  # odd sizes, stride 2
    (24, 24, 3, (1, 1), ((1, 1), (1, 1)), (9, 14)),
    (16, 32, 3, (1, 2), ((0, 2), (1, 0)), (10, 12)),  # asymmetric stride and padding
    (40, 40, 3, (2, 2), ((1, 1), (1, 1)), (12, 21)),  # the widest it takes
    (3, 16, 1, (1, 1), ((0, 0), (0, 0)), (5, 7)),     # 1x1
    (5, 16, 3, (1, 1), ((0, 0), (0, 0)), (3, 3)),     # a single output pixel, no border
])
def test_small_conv_equals_numpy_and_lax_conv(cin, cout, k, stride, pad, hw):
    _kernel_or_skip()
    rng = np.random.default_rng(cin * 100 + cout)
    x = rng.normal(size=(2, *hw, cin)).astype(np.float32)
    w = rng.normal(size=(k, k, cin, cout)).astype(np.float32)
    got = np.asarray(jax.jit(lambda x, w: native.small_conv(x, w, stride, pad))(x, w))
    np.testing.assert_allclose(got, numpy_conv(x, w, stride, pad), atol=2e-4, rtol=1e-5)
    ref = lax_conv(x, w, stride, pad)
    np.testing.assert_allclose(got, ref, atol=2e-4, rtol=1e-5)


def test_small_conv_gradient_is_lax_convs_and_vmap_runs_per_image():
    _kernel_or_skip()
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(2, 12, 10, 8)), jnp.float32)
    w = jnp.asarray(rng.normal(size=(3, 3, 8, 16)), jnp.float32)
    args = ((2, 2), ((1, 1), (1, 1)))

    def loss(conv):
        return lambda x, w: jnp.sum(jnp.sin(conv(x, w, *args)))

    ref = lax_conv
    g = jax.grad(loss(native.small_conv), argnums=(0, 1))(x, w)
    g_ref = jax.grad(loss(ref), argnums=(0, 1))(x, w)
    for a, b in zip(g, g_ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-4)
    # vmapped over a leading axis (the callers' per-example functions), weights shared
    xs = jnp.stack([x, 2 * x, -x])
    got = jax.jit(jax.vmap(lambda x: native.small_conv(x, w, *args)))(xs)
    for i in range(3):
        np.testing.assert_allclose(got[i], ref(xs[i], w, *args), atol=2e-4, rtol=1e-5)
    # vmapped over the weights: refused by name, not computed wrongly
    with pytest.raises(Exception, match="batched weights"):
        jax.block_until_ready(jax.jit(jax.vmap(lambda w: native.small_conv(x, w, *args)))(
            jnp.stack([w, w])))


def test_small_conv_refuses_shapes_it_is_not_written_for():
    x = jnp.zeros((1, 8, 8, 48))
    with pytest.raises(ValueError, match="does not support 48 -> 8 channels"):
        native.small_conv(x, jnp.zeros((3, 3, 48, 8)), (1, 1), ((1, 1), (1, 1)))
    with pytest.raises(ValueError, match="does not support 8 -> 12 channels"):
        native.small_conv(x[..., :8], jnp.zeros((3, 3, 8, 12)), (1, 1), ((1, 1), (1, 1)))
    with pytest.raises(ValueError, match="explicit padding"):
        native.small_conv(x[..., :8], jnp.zeros((3, 3, 8, 8)), (1, 1), "SAME")
    with pytest.raises(ValueError, match="dilation"):
        native.small_conv(x[..., :8], jnp.zeros((3, 3, 8, 8)), (1, 1), ((1, 1), (1, 1)),
                          rhs_dilation=(2, 2))
    with pytest.raises(ValueError, match="unknown native_convs mode 'fast'; known: auto"):
        native.check_mode("fast")
    assert native.supports(8, 24) and native.supports(40, 40)
    assert not native.supports(8, 4) and not native.supports(41, 8) and not native.supports(8, 48)


def test_library_build_errors_name_the_problem(tmp_path, monkeypatch):
    monkeypatch.setenv("ASYMLOC_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-compiler"))
    with pytest.raises(native.NativeKernelError, match="is not an executable"):
        native.library_path()
    monkeypatch.setenv("CXX", "false")  # a "compiler" that fails
    with pytest.raises(native.NativeKernelError, match="compiling .*small_conv.cc failed"):
        native.library_path()
    assert not list((tmp_path / "kernels").glob("*.so*"))  # nothing half-written left


def test_concurrent_builds_leave_one_whole_library(tmp_path, monkeypatch):
    _kernel_or_skip()
    monkeypatch.setenv("ASYMLOC_CACHE_DIR", str(tmp_path))
    with concurrent.futures.ThreadPoolExecutor(2) as ex:
        paths = list(ex.map(lambda _: native.library_path(), range(2)))
    assert paths[0] == paths[1]
    assert [p.name for p in (tmp_path / "kernels").iterdir()] == [paths[0].split("/")[-1]]
    import ctypes

    assert hasattr(ctypes.cdll.LoadLibrary(paths[0]), "AsymlocSmallConv")


def _custom_calls(fn, *args):
    return jax.jit(fn).lower(*args).as_text().count(native.TARGET)


def test_xfeat_modes_agree_and_auto_falls_back_with_a_warning(monkeypatch, caplog):
    _kernel_or_skip()
    from asymloc_jax.models import presets

    net, _ = presets.build("xfeat")
    v = presets.init_variables("xfeat", seed=0, size=(64, 96))
    x = jnp.asarray(np.random.default_rng(1).uniform(size=(2, 64, 96, 1)), jnp.float32)
    outs = {}
    for mode in ("native", "xla"):
        m = net.clone(native_convs=mode)
        outs[mode] = m.apply(v, x)
        # block1_1..3 and block2_0..1 run the kernel; nothing does under "xla"
        assert _custom_calls(m.apply, v, x) == (5 if mode == "native" else 0)
    for k in outs["xla"]:
        np.testing.assert_allclose(outs["native"][k], outs["xla"][k], atol=1e-4, rtol=1e-4)
    # where the kernel cannot be had: "auto" says so and runs XLA's; "native" raises
    monkeypatch.setattr(native, "available", lambda: (False, "no compiler (test)"))
    native._warn_fallback.cache_clear()
    with caplog.at_level(logging.WARNING, logger=native.__name__):
        auto = net.clone(native_convs="auto")
        assert _custom_calls(auto.apply, v, x) == 0
    assert "no compiler (test)" in caplog.text
    with pytest.raises(native.NativeKernelError, match="native_convs='native'.*no compiler"):
        net.clone(native_convs="native").apply(v, x)
    with pytest.raises(ValueError, match="unknown native_convs mode"):
        net.clone(native_convs="fast").apply(v, x)


def test_exports_and_multi_device_training_turn_the_kernel_off():
    from asymloc_jax.models import presets

    net, _ = presets.build("xfeat")
    assert net.native_convs == "auto"
    assert native.without_kernel(net).native_convs == "xla"
    assert native.without_kernel(None) is None
    from asymloc_jax.deploy import export

    class E:  # the extractor fields dense_fn reads
        family = presets.build("xfeat")[1]

    E.net = net
    E.variables = presets.init_variables("xfeat", seed=0, size=(64, 64))
    x = jnp.zeros((1, 64, 64, 1))
    text = jax.jit(export.dense_fn(E)).lower(x).as_text()
    assert native.TARGET not in text
    assert "reduce_window" in text  # the plain average pool, not the CPU glue's slice sums


def test_a_training_gradient_through_the_kernel_and_glue_equals_plain_xlas():
    """Train-mode BatchNorm, a student with XFeat's stem (kernel on block1_1..3, block2,
    block3 / fusion at 40 channels): the loss and every parameter gradient agree."""
    _kernel_or_skip()
    from asymloc_jax.models import presets

    net, _ = presets.build("xfeat-s170k")
    v = presets.init_variables("xfeat-s170k", seed=0, size=(64, 64))
    x = jnp.asarray(np.random.default_rng(4).uniform(size=(2, 64, 64, 1)), jnp.float32)

    def loss(params, m):
        out, _ = m.apply({"params": params, "batch_stats": v["batch_stats"]}, x, train=True,
                         mutable=["batch_stats"])
        return (jnp.mean(out["feats"] ** 2) + jnp.mean(jax.nn.log_softmax(out["cell_logits"]))
                + jnp.mean(out["reliability"]))

    plain = net.clone(native_convs="xla", fast_glue=False)
    assert _custom_calls(lambda p: loss(p, net), v["params"]) > 0
    lv, g = jax.jit(jax.value_and_grad(lambda p: loss(p, net)))(v["params"])
    lr, gr = jax.jit(jax.value_and_grad(lambda p: loss(p, plain)))(v["params"])
    np.testing.assert_allclose(lv, lr, rtol=1e-5)
    for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(gr)):
        np.testing.assert_allclose(a, b, rtol=1e-3, atol=1e-4 * float(jnp.max(jnp.abs(b))))
