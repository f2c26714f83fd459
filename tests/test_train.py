"""Training smoke test on a tiny generated set -> int8 export -> Classifier.load -> agrees with Keras.

Also: the paper model is the paper's Table I (22,657 parameters), the shipped design stays under 100k.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("tensorflow")

from handd.learn import augment, evaluate, train
from handd.listen import features, wavfile
from handd.listen.classifier import LABELS, Classifier

RATE = 16000


def _word(label_index: int, speaker: int, take: int) -> np.ndarray:
    """A toy 'word': two tones whose pitches depend on the label, a little different per speaker and take."""
    rng = np.random.default_rng([label_index, speaker, take])
    seconds = 0.5 + 0.1 * rng.random()
    t = np.arange(int(RATE * seconds)) / RATE
    base = 300 * (1 + label_index) * (1 + 0.03 * speaker)
    tone = np.sin(2 * np.pi * base * t) + 0.5 * np.sin(2 * np.pi * (base * 1.5 + 200 * t) * t)
    envelope = np.sin(np.pi * t / seconds)
    return 6000 * tone * envelope + rng.standard_normal(t.size) * 30


@pytest.fixture(scope="module")
def toy_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("toy")
    rows = []
    for speaker in range(5):  # 5 speakers of one source: 3 train, 1 val, 1 test
        for index, label in enumerate(LABELS):
            for take in range(3):
                relative = f"{label}/s{speaker}_{take}.wav"
                (root / label).mkdir(exist_ok=True)
                wavfile.write(root / relative, _word(index, speaker, take))
                rows.append(
                    {
                        "path": relative,
                        "label": label,
                        "word": label,
                        "source": "toy",
                        "speaker": f"s{speaker}",
                    }
                )
    (root / "_background_noise_").mkdir()
    wavfile.write(
        root / "_background_noise_" / "hiss.wav", np.random.default_rng(0).standard_normal(3 * RATE) * 300
    )
    with (root / "manifest.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    return root


def test_paper_model_is_table_one() -> None:
    model = train.build_model("paper", features.PAPER.shape, 0.0, 1.0)
    assert train.count_parameters(model) == (train.PAPER_PARAMETERS, 22577) == (22657, 22577)
    shapes = {layer.name: tuple(layer.output.shape[1:]) for layer in model.layers}
    assert shapes["conv1"] == (120, 65, 8)
    assert shapes["pool1"] == (17, 13, 8)
    assert shapes["conv2"] == (11, 9, 32)
    assert shapes["pool2"] == (2, 3, 32)
    assert shapes["flatten"] == (192,)
    assert shapes["scores"] == (len(LABELS),)


def test_shipped_design_is_under_100k_parameters() -> None:
    total, _ = train.count_parameters(train.build_model("kws", features.LOGMEL.shape, 0.0, 1.0))
    assert total <= 100_000


def test_train_export_load_and_agree(
    toy_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "models" / "toy.tflite"
    settings = train.quick_settings(
        arch="kws",
        epochs=8,
        copies=2,
        batch_size=8,
        patience=8,
        synth=False,
        processes=1,
        representative=60,
        learning_rate=5e-3,
    )
    result = train.run(toy_folder, out, settings, tmp_path / "cache")

    sidecar = json.loads(out.with_suffix(".json").read_text())
    assert sidecar == result.sidecar | {"tflite_sha256": sidecar["tflite_sha256"]}
    assert sidecar["format"] == "handd-model/1" and sidecar["labels"] == list(LABELS)
    assert sidecar["feature"] == train.FEATURE_OF_ARCH["kws"].to_dict() == features.LOGMEL_FLOOR.to_dict()
    assert (
        sidecar["input"]["quantization"]["dtype"] == "int8"
        and sidecar["output"]["quantization"]["dtype"] == "int8"
    )
    assert sidecar["input"]["shape"] == [1, 40, 98, 1]
    assert sidecar["architecture"] == "kws" and sidecar["parameters"] > sidecar["trainable_parameters"] > 0
    split = sidecar["training_data"]["split"]
    assert (split["train"]["speakers"], split["val"]["speakers"], split["test"]["speakers"]) == (3, 1, 1)
    assert "background noise at 5-30 dB SNR" in sidecar["training_data"]["noisy_validation_and_test"]
    for variant in ("float", "int8"):
        for name in ("val", "test", "val noisy", "test noisy"):
            assert 0.0 <= sidecar["metrics"][variant][name]["balanced_accuracy"] <= 1.0
            assert set(sidecar["metrics"][variant][name]["at_threshold"]) == {"0.5", "0.7"}
    report = out.parent / "toy-report"
    assert (report / "summary.md").is_file() and (report / "curves.png").is_file()
    # The data by a relative path (the toy folder is outside the working folder: its name), never this
    # machine's absolute one; nothing left of the staging folder; the console without Keras' export dump.
    assert sidecar["training_data"]["folder"] == toy_folder.name
    assert sorted(p.name for p in out.parent.iterdir()) == ["toy-report", "toy.json", "toy.tflite"]
    console = capsys.readouterr().out
    assert "Saved artifact" not in console and "TensorSpec" not in console
    epochs = [line for line in console.splitlines() if line.startswith("epoch ")]
    assert len(epochs) == 8 and all(" s left" in line or " min left" in line for line in epochs[:-1])
    assert console.strip().endswith(f"handd train: {out} in {sidecar['training']['minutes']} min")

    classifier = Classifier.load(out)
    x = np.concatenate([result.val.x, result.test.x])
    keras_probs = result.model.predict(x[..., None], verbose=0)
    int8_probs = evaluate.int8_scores(classifier, x)
    assert np.abs(keras_probs - int8_probs).max() < 0.1
    decided = np.abs(np.sort(keras_probs, axis=1)[:, -1] - np.sort(keras_probs, axis=1)[:, -2]) > 0.1
    assert decided.sum() > len(x) // 2, "the toy model should be sure about most clips"
    agree = np.argmax(keras_probs, axis=1) == np.argmax(int8_probs, axis=1)
    assert agree[decided].all()

    # The same audio through Classifier.classify (features from the waveform) gives the same answer.
    clip = wavfile.one_second(wavfile.read(toy_folder / "two" / "s0_0.wav"))
    direct = classifier.classify(clip)
    assert direct.scores == classifier.predict(features.compute(clip, features.LOGMEL_FLOOR)).scores


def test_spec_augment_batch_masks_each_feature_differently() -> None:
    x = np.random.default_rng(0).standard_normal((4, 40, 98)).astype(np.float32)
    masked = train.spec_augment_batch(x, np.random.default_rng(1), max_freq=5, max_time=12)
    assert masked.shape == x.shape
    changed = masked != x
    assert changed.any(axis=(1, 2)).sum() >= 3
    assert not all(np.array_equal(changed[0], changed[i]) for i in range(1, 4))


def test_noisy_windows_are_fixed_draws_over_the_background(toy_folder: Path, tmp_path: Path) -> None:
    from handd.learn import data
    from handd.learn.augment import AugmentSettings

    dataset = data.load_folder(toy_folder)
    clips = dataset.select("val")
    noise = [wavfile.read(path) for path in dataset.noise]
    params = train.FEATURE_OF_ARCH["kws"]

    def features_of(mode: train.WindowMode, cache: str) -> train.FeatureSet:
        settings = train.quick_settings(processes=1)
        return train.feature_set(clips, params, tmp_path / cache, settings, AugmentSettings(), noise, mode)

    clean, noisy = features_of("clean", "a"), features_of("noisy", "a")
    assert noisy.x.shape == clean.x.shape and list(noisy.y) == list(clean.y)
    assert np.abs(noisy.x - clean.x).mean() > 0.1, "the noise must show in the features"
    assert np.array_equal(features_of("noisy", "b").x, noisy.x), "one fixed draw per clip, cached or not"
    # The same windows as `handd eval clips --noisy` scores (augment.noisy_window, seed 0, clip index).
    window = augment.noisy_window(wavfile.one_second(wavfile.read(clips[1].path)), noise, 0, 1)
    assert np.allclose(features.compute(window, params), noisy.x[1], rtol=2e-3, atol=0.02)


def test_soften_keeps_the_order_and_flattens() -> None:
    probs = np.array([[0.9, 0.05, 0.03, 0.01, 0.004, 0.003, 0.002, 0.0005, 0.0005]], np.float32)
    assert np.allclose(train.soften(probs, 1.0), probs / probs.sum(), atol=1e-6)
    soft = train.soften(probs, 3.0)
    assert np.isclose(soft.sum(), 1.0) and list(np.argsort(soft[0])) == list(np.argsort(probs[0]))
    assert soft[0, 0] < 0.9 and soft[0, 1] > 0.05, "a temperature moves weight to the runners-up"
    zero = np.zeros((1, len(LABELS)), np.float32)
    zero[0, 3] = 1.0
    assert np.isfinite(train.soften(zero, 3.0)).all() and train.soften(zero, 3.0)[0].argmax() == 3


def test_distillation_loss_mixes_hard_labels_and_the_teacher() -> None:
    from keras import ops

    rng = np.random.default_rng(0)
    logits = rng.standard_normal((6, len(LABELS))) * 2
    student = (np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)).astype(np.float32)
    labels = rng.integers(0, len(LABELS), 6)
    cross_entropy = -np.log(student[np.arange(6), labels])

    def loss(weight: float, temperature: float, teacher: np.ndarray) -> np.ndarray:
        target = np.concatenate([labels[:, None], train.soften(teacher, temperature)], axis=1)
        fn = train.distillation_loss(weight, temperature)
        return np.asarray(ops.convert_to_numpy(fn(target.astype(np.float32), student)))

    other = rng.permutation(student, axis=1)
    assert np.allclose(loss(0.0, 3.0, other), cross_entropy, rtol=1e-5), "weight 0: the hard labels alone"
    # Weight 1, the teacher saying what the student says: nothing to learn, whatever the hard label.
    assert np.allclose(loss(1.0, 3.0, student), 0.0, atol=1e-5)
    away = loss(1.0, 3.0, other)
    assert (away > 0.01).all(), "a teacher that disagrees costs"
    # Hinton's T^2: at T 1 the soft term is the KL divergence itself.
    teacher = train.soften(other, 1.0)
    kl = (teacher * (np.log(teacher) - np.log(student))).sum(axis=1)
    assert np.allclose(loss(1.0, 1.0, other), kl, rtol=1e-4, atol=1e-6)
    assert np.allclose(loss(0.5, 1.0, other), 0.5 * cross_entropy + 0.5 * kl, rtol=1e-4, atol=1e-6)


def test_distilled_training_caches_the_teacher_and_records_it(
    toy_folder: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from handd.learn import data
    from handd.listen.classifier import sha256_of

    # Any handd model can teach; the shipped kws model is small and reads a 1 s window.
    teacher_path = Path(__file__).resolve().parents[1] / "models" / "kws.tflite"
    clips = data.load_folder(toy_folder).select("train")
    cache = tmp_path / "cache"
    probs, info = train.teacher_scores(clips, teacher_path, cache, processes=1)
    assert probs.shape == (len(clips), len(LABELS)) and np.allclose(probs.sum(axis=1), 1.0, atol=0.05)
    assert info["sha256"] == sha256_of(teacher_path) and info["window_samples"] == 16000
    teacher = Classifier.load(teacher_path)
    window = wavfile.one_second(wavfile.read(clips[4].path), teacher.window_samples)
    assert np.allclose(probs[4], teacher.scores(features.compute(window, teacher.params)))

    def not_again(path: Path) -> np.ndarray:
        raise AssertionError("the teacher's scores must come from the cache")

    monkeypatch.setattr(train, "_teacher_scores_of", not_again)
    again, _ = train.teacher_scores(clips, teacher_path, cache, processes=1)
    assert np.array_equal(again, probs)

    out = tmp_path / "student.tflite"
    settings = train.quick_settings(
        epochs=1, copies=1, batch_size=16, synth=False, processes=1, representative=20,
        teacher=str(teacher_path), temperature=2.0,
    )  # fmt: skip
    result = train.run(toy_folder, out, settings, cache)
    recorded = json.loads(out.with_suffix(".json").read_text())["training"]
    assert (
        recorded["teacher"] == info
        and recorded["temperature"] == 2.0 == result.sidecar["training"]["temperature"]
    )
    assert not Path(recorded["teacher"]["file"]).is_absolute(), "named by a relative path"
    Classifier.load(out)


def test_a_run_that_fails_leaves_the_old_model_and_sidecar(
    toy_folder: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """A full disk at the last step (the report): one stderr line, exit 1, and the model that was there
    before still there with its own sidecar (nothing new without its sidecar, nothing half-written)."""
    import errno
    import shutil

    from handd import cli

    shipped = Path(__file__).resolve().parents[1] / "models" / "kws.tflite"
    out = tmp_path / "models" / "kws.tflite"
    out.parent.mkdir()
    shutil.copy(shipped, out)
    shutil.copy(shipped.with_suffix(".json"), out.with_suffix(".json"))
    before = {p.name: p.read_bytes() for p in out.parent.iterdir()}

    def full(self: evaluate.Report, folder: Path) -> str:
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(evaluate.Report, "write", full)
    args = ["train", str(toy_folder), "--out", str(out), "--synth", "off", "--epochs", "1"]
    assert cli.main([*args, "--cache", str(tmp_path / "cache")]) == 1
    err = [line for line in capsys.readouterr().err.splitlines() if line.startswith("handd train: ")]
    assert err == [
        f"handd train: No space left on device (while writing {out}, its sidecar and the report "
        f"{out.parent / 'kws-report'})"
    ]
    assert {p.name: p.read_bytes() for p in out.parent.iterdir()} == before
    Classifier.load(out)
