"""The DRN block classifier: network shape, training helpers, calibration, projection."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from opi_runner.classifiers import drn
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


def test_fit_keeps_the_weights_of_the_best_validation_step(monkeypatch) -> None:
    """Evaluations at steps 2, 4, 6 score 0.3, 0.9, 0.9: the weights kept are step 6's (ties
    prefer the later step), not the last step's nor step 4's; then 0.3, 0.9, 0.5: step 4's."""
    states, actions, labels = square_world(48, seed=6)
    for scores, best in (([0.3, 0.9, 0.5], 4), ([0.3, 0.9, 0.9], 6)):
        clf = small_classifier(steps=7, eval_every=2, calibrate=False)
        snapshots: list[dict] = []
        pending = list(scores)

        def scored(y_true, y_pred, clf=clf, snapshots=snapshots, pending=pending) -> float:
            snapshots.append({k: v.detach().clone() for k, v in clf.network_.state_dict().items()})
            return pending.pop(0) if pending else -1.0  # after training: the final report

        monkeypatch.setattr(drn, "_balanced_accuracy", scored)
        metrics = clf.fit(states, actions, labels, 3, seed=0)
        assert len(snapshots) == 5  # steps 2, 4, 6, the last step (7), then the final report
        assert metrics["best_step"] == best
        kept = clf.network_.state_dict()
        for name, value in snapshots[best // 2 - 1].items():
            torch.testing.assert_close(kept[name], value, rtol=0, atol=0)
        assert any(not torch.equal(kept[k], v) for k, v in snapshots[3].items())  # not the last step's


def record_training_batches(clf: DRNBlockClassifier) -> list[np.ndarray]:
    """Spy on the logits computed in training mode: the actions of every training batch."""
    batches: list[np.ndarray] = []
    logits_at = clf._logits_at

    def spy(images, hand, actions):
        if clf.network_.training:
            batches.append(np.array(actions))
        return logits_at(images, hand, actions)

    clf._logits_at = spy  # type: ignore[method-assign]
    return batches


@pytest.mark.parametrize("oversample", [True, False])
def test_training_batches_oversample_minorities_from_the_training_split_only(oversample: bool) -> None:
    states, _, _ = square_world(66, seed=7)
    actions = np.random.default_rng(7).permutation(SIZE * SIZE)[:66]  # one distinct action per example
    labels = np.array([0] * 48 + [1] * 12 + [2] * 6)
    train, val = stratified_split(labels, 0.25, seed=0)
    train_counts = np.bincount(labels[train], minlength=3)
    largest = int(train_counts.max())
    epoch = 3 * largest if oversample else len(train)  # one pass over the (oversampled) pool
    batch = max(b for b in range(1, 21) if epoch % b == 0)  # steps * batch = exactly one pass
    clf = small_classifier(
        steps=epoch // batch, batch_size=batch, eval_every=1000, val_fraction=0.25, oversample=oversample
    )
    batches = record_training_batches(clf)
    clf.fit(states, actions, labels, 3, seed=0)
    seen = np.concatenate(batches)
    assert len(batches) == epoch // batch and len(seen) == epoch
    example = {int(a): i for i, a in enumerate(actions)}
    index = np.array([example[int(a)] for a in seen])
    assert not np.isin(index, val).any()  # the held-out split is never trained on
    assert set(train.tolist()) <= set(index.tolist())  # every training example is used
    counts = np.bincount(labels[index], minlength=3)
    assert counts.tolist() == ([largest] * 3 if oversample else train_counts.tolist())


def network_logits(clf: DRNBlockClassifier, states: dict, actions: np.ndarray) -> np.ndarray:
    """Uncalibrated logits at each action's pixel, straight from the network."""
    with torch.no_grad():
        maps = clf.network_.eval()(torch.from_numpy(states["image"]), torch.from_numpy(states["hand"]))
    flat = maps.flatten(2).numpy()
    return flat[np.arange(len(actions)), :, actions]


def test_fit_calibrates_on_the_validation_split_and_predictions_apply_the_temperature() -> None:
    states, actions, labels = square_world(48, seed=8)
    clf = small_classifier(steps=6, batch_size=16, eval_every=3, learning_rate=0.05)
    metrics = clf.fit(states, actions, labels, 3, seed=0)
    _, val = stratified_split(labels, clf.val_fraction, seed=0)
    logits = network_logits(clf, states, actions)
    temperature, before, after = fit_temperature(logits[val], labels[val])
    assert clf.temperature_ == pytest.approx(temperature, rel=1e-3) and abs(clf.temperature_ - 1.0) > 0.05
    assert metrics["temperature"] == clf.temperature_
    assert metrics["val_nll"] == pytest.approx(before, rel=1e-4)
    assert metrics["val_nll_calibrated"] == pytest.approx(after, rel=1e-4)

    def softmax(z: np.ndarray) -> np.ndarray:
        e = np.exp(z - z.max(axis=1, keepdims=True))
        return e / e.sum(axis=1, keepdims=True)

    for t in (clf.temperature_, 3.0):  # the fitted temperature, and any other one set later
        clf.temperature_ = t
        np.testing.assert_allclose(clf.predict_proba(states, actions), softmax(logits / t), rtol=1e-4, atol=1e-6)
        _, confidence = clf.predict_all_actions({k: v[:1] for k, v in states.items()})
        np.testing.assert_allclose(confidence[0, actions[:1]], softmax(logits[:1] / t).max(axis=1), rtol=1e-4)

    uncalibrated = small_classifier(steps=6, batch_size=16, eval_every=3, learning_rate=0.05, calibrate=False)
    metrics = uncalibrated.fit(states, actions, labels, 3, seed=0)
    assert uncalibrated.temperature_ == 1.0 and metrics["val_nll_calibrated"] == metrics["val_nll"]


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
