"""The DRN block classifier: network shape, training helpers, calibration, projection."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from opi_runner.classifiers.drn import (
    DilatedResidualNetwork,
    DRNBlockClassifier,
    fit_temperature,
    memory_format_for,
    oversample_indices,
    step_learning_rate,
    stratified_split,
)

torch.set_num_threads(1)

SIZE = 28


def square_world(n: int, seed: int, size: int = SIZE) -> tuple[dict, np.ndarray, np.ndarray]:
    """Depth images with one 10x10 square; label 0 outside it, 1 + hand inside it.

    Half of the actions hit the square, so every label is common. Actions keep 2 pixels away
    from the square's edge (the logit maps have 1/4 of the image resolution, so edges blur):
    the labelling depends only on the pixel under the action and the hand state, with a
    margin, i.e. it is trivially separable by a conv net.
    """
    rng = np.random.default_rng(seed)
    images = np.zeros((n, 1, size, size), dtype=np.float32)
    hand = rng.integers(0, 2, n).astype(np.int64)
    actions = np.empty(n, dtype=np.int64)
    labels = np.empty(n, dtype=np.int64)
    yy, xx = np.mgrid[:size, :size]
    for i in range(n):
        y, x = rng.integers(0, size - 10, 2)
        images[i, 0, y : y + 10, x : x + 10] = 1.0
        inside = rng.random() < 0.5
        if inside:
            ay, ax = y + rng.integers(2, 8), x + rng.integers(2, 8)
        else:
            far = np.maximum(np.maximum(y - 2 - yy, yy - (y + 11)), np.maximum(x - 2 - xx, xx - (x + 11))) > 0
            ay, ax = divmod(int(rng.choice(np.flatnonzero(far))), size)
        actions[i] = ay * size + ax
        labels[i] = 1 + hand[i] if inside else 0
    return {"image": images, "hand": hand}, actions, labels


def small_classifier(**kwargs) -> DRNBlockClassifier:
    params = dict(filters=8, steps=4, batch_size=16, eval_every=2, predict_batch_size=4, device="cpu")
    params.update(kwargs)
    return DRNBlockClassifier(**params)


@pytest.fixture(scope="module")
def fitted() -> tuple[DRNBlockClassifier, dict]:
    states, actions, labels = square_world(48, seed=0)
    clf = small_classifier()
    clf.fit(states, actions, labels, 3, seed=0)
    return clf, states


# ----------------------------------------------------------------------------- network
@pytest.mark.parametrize("size, low", [(28, 7), (30, 8), (56, 14)])
def test_network_shapes(size: int, low: int) -> None:
    net = DilatedResidualNetwork(num_blocks=3, filters=8).eval()
    image = torch.rand(2, 1, size, size)
    with torch.no_grad():
        assert net.low_res_logits(image).shape == (2, 2, 3, low, low)  # downsampled twice
        assert net(image, torch.tensor([0, 1])).shape == (2, 3, size, size)


def test_filter_cap_sets_widths() -> None:
    widths = {
        f: {m.out_channels for m in DilatedResidualNetwork(4, filters=f).modules() if isinstance(m, torch.nn.Conv2d)}
        for f in (16, 32)
    }
    assert widths[16] == {16, 8}  # 8 = 2K logit maps
    assert widths[32] == {16, 32, 8}  # the pre-conv and the first block keep 16


def test_hand_state_selects_its_maps() -> None:
    torch.manual_seed(0)
    net = DilatedResidualNetwork(num_blocks=3, filters=8).eval()
    with torch.no_grad():
        net.logits.bias.copy_(torch.tensor([0.0, 1.0, 2.0, 5.0, 6.0, 7.0]))  # hand maps differ
        image = torch.rand(3, 1, SIZE, SIZE)
        hand = torch.tensor([1, 0, 1])
        out = net(image, hand)
        low = net.low_res_logits(image)
        for i in range(3):
            expected = F.interpolate(low[i : i + 1, hand[i]], size=(SIZE, SIZE), mode="bilinear", align_corners=False)
            torch.testing.assert_close(out[i : i + 1], expected)
        flipped = net(image, 1 - hand)
    assert not torch.allclose(out, flipped)


# ----------------------------------------------------------------------------- training helpers
def test_learning_rate_schedule_matches_paper() -> None:
    rates = {step: step_learning_rate(step, 1500, 0.1) for step in (1, 500, 501, 1000, 1001, 1500)}
    assert rates[1] == pytest.approx(0.1) and rates[500] == pytest.approx(0.1)
    assert rates[501] == pytest.approx(0.01) and rates[1000] == pytest.approx(0.01)
    assert rates[1001] == pytest.approx(0.001) and rates[1500] == pytest.approx(0.001)


def test_oversampling_balances_classes() -> None:
    labels = np.array([0] * 20 + [1] * 5 + [2] * 1 + [3] * 9)
    index = oversample_indices(labels, np.random.default_rng(0))
    counts = np.bincount(labels[index])
    assert counts.tolist() == [20, 20, 20, 20]
    assert set(range(len(labels))) <= set(index.tolist())  # no original example dropped


def test_stratified_split() -> None:
    labels = np.array([0] * 50 + [1] * 20 + [2] * 10 + [3] * 1)
    train, val = stratified_split(labels, 0.2, seed=0)
    assert len(np.intersect1d(train, val)) == 0
    assert np.array_equal(np.sort(np.concatenate([train, val])), np.arange(len(labels)))
    assert np.bincount(labels[val], minlength=4).tolist() == [10, 4, 2, 0]
    assert 80 in train  # the single example of block 3 cannot be held out


def test_stratified_split_tiny_classes() -> None:
    labels = np.array([0, 0, 1, 1, 2])
    train, val = stratified_split(labels, 0.2, seed=0)
    assert sorted(labels[val].tolist()) == [0, 1]  # one of each splittable block
    assert sorted(labels[train].tolist()) == [0, 1, 2]
    train, val = stratified_split(np.array([0, 1, 2]), 0.2, seed=0)
    assert len(val) == 0 and len(train) == 3


def test_temperature_scaling_lowers_nll_of_overconfident_logits() -> None:
    rng = np.random.default_rng(0)
    labels = rng.integers(0, 4, 500)
    predicted = np.where(rng.random(500) < 0.7, labels, rng.integers(0, 4, 500))  # 70% right
    logits = 12.0 * np.eye(4)[predicted]  # but ~100% sure
    temperature, before, after = fit_temperature(logits, labels)
    assert temperature > 1.0
    assert after < before


def test_temperature_scaling_sharpens_underconfident_logits() -> None:
    labels = np.arange(200) % 3
    logits = 0.1 * np.eye(3)[labels]  # always right, barely above uniform
    temperature, before, after = fit_temperature(logits, labels)
    assert temperature < 1.0 and after < before


# ----------------------------------------------------------------------------- classifier
def test_invalid_parameters_raise() -> None:
    with pytest.raises(ValueError, match="filters"):
        DRNBlockClassifier(filters=0)
    with pytest.raises(ValueError, match="val_fraction"):
        DRNBlockClassifier(val_fraction=1.0)
    with pytest.raises(ValueError, match="steps"):
        DRNBlockClassifier(steps=0)
    with pytest.raises(ValueError, match="device"):
        DRNBlockClassifier(device="nonsense")


def test_fit_rejects_out_of_range_labels_and_actions() -> None:
    states, actions, labels = square_world(8, seed=1)
    with pytest.raises(ValueError, match="labels"):
        small_classifier().fit(states, actions, labels, 2, seed=0)  # labels reach 2
    with pytest.raises(ValueError, match="actions"):
        small_classifier().fit(states, actions + SIZE * SIZE, labels, 3, seed=0)


def test_predict_all_actions_shapes_and_one_forward_per_batch(fitted) -> None:
    clf, states = fitted
    calls = []
    handle = clf.network_.register_forward_hook(lambda *_: calls.append(1))
    try:
        blocks, confidence = clf.predict_all_actions({k: v[:10] for k, v in states.items()})
    finally:
        handle.remove()
    assert len(calls) == 3  # 10 states in batches of 4
    assert blocks.shape == confidence.shape == (10, SIZE * SIZE) == (10, clf.num_actions)
    assert blocks.dtype == np.int64 and confidence.dtype == np.float32
    assert blocks.min() >= 0 and blocks.max() < 3
    assert np.all(confidence >= 1 / 3 - 1e-5) and np.all(confidence <= 1 + 1e-6)


def test_predict_all_actions_agrees_with_predict_proba(fitted) -> None:
    clf, states = fitted
    one = {k: v[3:4] for k, v in states.items()}
    blocks, confidence = clf.predict_all_actions(one)
    actions = np.arange(0, SIZE * SIZE, 7)
    proba = clf.predict_proba({k: np.repeat(v, len(actions), axis=0) for k, v in one.items()}, actions)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0, rtol=1e-5)
    np.testing.assert_allclose(confidence[0, actions], proba.max(axis=1), rtol=1e-4, atol=1e-6)
    sure = np.sort(proba, axis=1)[:, -1] - np.sort(proba, axis=1)[:, -2] > 1e-4  # skip near-ties
    assert np.array_equal(blocks[0, actions][sure], proba.argmax(axis=1)[sure])


def test_block_without_examples_is_never_predicted() -> None:
    states, actions, labels = square_world(32, seed=2)
    labels = np.minimum(labels, 1)  # blocks 0 and 1 only, K = 3
    clf = small_classifier()
    clf.fit(states, actions, labels, 3, seed=0)
    assert np.all(clf.predict_proba(states, actions)[:, 2] < 1e-6)
    blocks, _ = clf.predict_all_actions(states)
    assert not np.any(blocks == 2)


def test_same_seed_same_model_on_cpu() -> None:
    states, actions, labels = square_world(40, seed=3)
    runs = []
    for seed in (5, 5, 6):
        clf = small_classifier(steps=3)
        metrics = clf.fit(states, actions, labels, 3, seed=seed)
        metrics.pop("seconds")
        runs.append((metrics, clf.predict_proba(states, actions)))
    assert runs[0][0] == runs[1][0]
    np.testing.assert_array_equal(runs[0][1], runs[1][1])
    assert not np.array_equal(runs[0][1], runs[2][1])


def test_learns_a_separable_labelling() -> None:
    states, actions, labels = square_world(400, seed=4)
    clf = DRNBlockClassifier(filters=8, steps=90, batch_size=32, eval_every=30, device="cpu")
    metrics = clf.fit(states, actions, labels, 3, seed=0)
    assert metrics["val_balanced_accuracy"] >= 0.9
    test_states, test_actions, test_labels = square_world(200, seed=5)
    predicted = clf.predict(test_states, test_actions)
    for block in range(3):  # every block, not just the majority "outside" one
        assert np.mean(predicted[test_labels == block] == block) >= 0.85
    assert 0.0 < metrics["temperature"] and metrics["val_nll_calibrated"] <= metrics["val_nll"]


def test_fitted_classifier_survives_pickling(fitted) -> None:
    clf, states = fitted
    copy = pickle.loads(pickle.dumps(clf))  # the pipeline caches the final classifier this way
    few = {k: v[:3] for k, v in states.items()}
    np.testing.assert_array_equal(copy.predict_all_actions(few)[0], clf.predict_all_actions(few)[0])
    assert copy.temperature_ == clf.temperature_ and copy.num_actions == clf.num_actions


# ----------------------------------------------------------------------------- CPU kernels
@pytest.mark.parametrize("filters", [8, 16])
def test_fit_at_56px_in_the_production_memory_format(filters: int) -> None:
    """A few training steps at 56x56, batch 16, in the format ``fit`` picks.

    torch 2.13's oneDNN backward segfaults on AVX-512 CPUs for an 8-filter DRN in
    channels_last; the classifier must never take that path, whatever ``filters`` is.
    """
    states, actions, labels = square_world(40, seed=1, size=56)
    clf = small_classifier(filters=filters, steps=5, batch_size=16, eval_every=5)
    metrics = clf.fit(states, actions, labels, 3, seed=0)
    assert clf.memory_format is memory_format_for(filters)
    assert (clf.memory_format is torch.channels_last) == (filters >= 16)
    assert clf.network_ is not None
    assert clf.network_.pre[0].weight.is_contiguous(memory_format=clf.memory_format)
    assert np.isfinite(metrics["val_nll"])
    blocks, confidence = clf.predict_all_actions({k: v[:2] for k, v in states.items()})
    assert blocks.shape == (2, 56 * 56) and np.all((confidence > 0) & (confidence <= 1))
