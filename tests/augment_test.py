"""The device photometric recipe (asymloc_jax/augment.py) against each operation's
definition: OpenCV for the blurs, NumPy formulas for the point operations, sample
statistics for the draws."""

import cv2
import jax
import jax.numpy as jnp
import ml_collections as mlc
import numpy as np
import pytest

from asymloc_jax import augment
import experiments.silk as silk_cfg

IMG = np.random.default_rng(0).random((40, 52)).astype(np.float32)


def _only(op, **extra):
    """data.augment with p_any = 1 and every p zero except `op`'s, which is 1."""
    cfg = silk_cfg.get_config("smoke").data.augment.copy_and_resolve_references()
    with cfg.unlocked():
        cfg.p_any = 1.0
        for k in list(cfg):
            if k.startswith("p_") and k != "p_any":
                cfg[k] = 1.0 if k == op else 0.0
        for k, v in extra.items():
            cfg[k] = v
    return cfg


@pytest.mark.parametrize("k", [3, 5, 7, 9])
def test_box_blur_is_cv2_blur(k):
    got = np.asarray(augment.blur(jnp.asarray(IMG), k // 2, 4))
    np.testing.assert_allclose(got, cv2.blur(IMG, (k, k)), atol=1e-6)


@pytest.mark.parametrize("k, angle", [(3, 0.0), (3, 45.0), (5, 30.0), (7, 100.0),
                                      (9, 77.0), (9, 135.0), (9, 179.0)])
def test_motion_blur_is_the_rotated_line_kernel_of_cv2(k, angle):
    kern = np.zeros((k, k), np.float32)
    kern[k // 2] = 1.0
    rot = cv2.getRotationMatrix2D(((k - 1) / 2, (k - 1) / 2), angle, 1.0)
    kern = cv2.warpAffine(kern, rot, (k, k))
    ref = cv2.filter2D(IMG, -1, kern / kern.sum())
    got = np.asarray(augment.motion_blur(jnp.asarray(IMG), k // 2, angle, 4))
    np.testing.assert_allclose(got, ref, atol=1e-5)


def _apply(cfg, seed=0, img=IMG):
    return np.asarray(jax.jit(lambda k, x: augment.photometric(k, x, cfg))(
        jax.random.key(seed), jnp.asarray(img)))


def test_gamma_value_shift_and_brightness_contrast_follow_their_formulas():
    # a range of one value makes the draw known
    out = _apply(_only("p_gamma", gamma=(0.4, 0.4)))
    np.testing.assert_allclose(out, np.power(IMG, 0.4), rtol=1e-5)
    out = _apply(_only("p_hsv", value_shift=(-60.0, -60.0)))
    np.testing.assert_allclose(out, np.clip(IMG - 60.0 / 255.0, 0, 1), atol=1e-6)
    out = _apply(_only("p_brightness_contrast", brightness=(-0.2, -0.2),
                       contrast=(0.25, 0.25)))
    np.testing.assert_allclose(out, np.clip((IMG - 0.5) * 1.25 + 0.5 - 0.2, 0, 1),
                               atol=1e-6)


def test_noise_has_the_drawn_variance():
    flat = np.full((200, 200), 0.5, np.float32)
    out = _apply(_only("p_noise", noise_var=(40.0, 40.0)), img=flat)
    assert abs(out.mean() - 0.5) < 0.002
    assert np.std(out - 0.5) == pytest.approx(np.sqrt(40.0) / 255.0, rel=0.03)


def test_each_operation_fires_with_its_probability():
    cfg = _only("p_blur")
    with cfg.unlocked():
        cfg.p_blur = 0.3
    keys = jax.random.split(jax.random.key(1), 400)
    f = jax.jit(jax.vmap(lambda k: augment.photometric(k, jnp.asarray(IMG), cfg)))
    changed = np.abs(np.asarray(f(keys)) - IMG).max(axis=(1, 2)) > 1e-4
    assert changed.mean() == pytest.approx(0.3, abs=0.07)  # 400 draws: s.e. 0.023
    with cfg.unlocked():
        cfg.p_any = 0.0  # the whole pipeline off
    np.testing.assert_array_equal(np.asarray(f(keys[:8])), np.broadcast_to(IMG, (8,) +
                                                                           IMG.shape))


def test_the_full_recipe_is_seeded_bounded_and_jits_under_vmap():
    cfg = silk_cfg.get_config("smoke").data.augment
    a, b, c = _apply(cfg, 5), _apply(cfg, 5), _apply(cfg, 6)
    np.testing.assert_array_equal(a, b)
    assert a.min() >= 0.0 and a.max() <= 1.0
    assert not np.array_equal(a, c)
    assert isinstance(cfg, mlc.ConfigDict)
