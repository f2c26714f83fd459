"""Convert resemblyzer's GE2E speaker encoder to TFLite (`handd.listen.speaker` runs it).

resemblyzer ships its weights in the wheel (``resemblyzer/pretrained.pt``, Apache-2.0). The Keras rebuild:
mel filterbank (librosa's, 201 -> 40, bias-free dense) -> LSTM 256 x 3 -> dense 256 ReLU; torch's LSTM gate
order (input, forget, cell, output) is Keras's, and torch's two biases add up to Keras's one. The float
model is written as is (the LSTM's state stays float; about 1.4 M parameters, 5.7 MB), and checked against
resemblyzer's own output on the same frames before it is written. Needs torch, librosa, resemblyzer and
tensorflow: offline only, never on the device.
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from handd.listen.speaker import N_FFT, PARTIAL_FRAMES, SAMPLE_RATE, SIDECAR_FORMAT, power_frames


def convert(out: Path, check_samples: Any = None) -> dict[str, Any]:
    import librosa
    import resemblyzer
    import tensorflow as tf
    import torch

    weights_path = Path(resemblyzer.__file__).parent / "pretrained.pt"
    state = torch.load(weights_path, map_location="cpu")["model_state"]
    mel = librosa.filters.mel(sr=SAMPLE_RATE, n_fft=N_FFT, n_mels=40).astype(np.float32)  # (40, 201)

    inputs = tf.keras.Input((PARTIAL_FRAMES, N_FFT // 2 + 1), batch_size=1, name="power")
    x = tf.keras.layers.Dense(40, use_bias=False, name="mel")(inputs)
    lstms = []
    for layer in range(3):
        lstm = tf.keras.layers.LSTM(256, return_sequences=layer < 2, name=f"lstm{layer}")
        lstms.append(lstm)
        x = lstm(x)
    dense = tf.keras.layers.Dense(256, activation="relu", name="linear")
    outputs = dense(x)
    model = tf.keras.Model(inputs, outputs)
    model.get_layer("mel").set_weights([mel.T])
    for layer, lstm in enumerate(lstms):
        w_ih = state[f"lstm.weight_ih_l{layer}"].numpy()
        w_hh = state[f"lstm.weight_hh_l{layer}"].numpy()
        bias = state[f"lstm.bias_ih_l{layer}"].numpy() + state[f"lstm.bias_hh_l{layer}"].numpy()
        lstm.set_weights([w_ih.T, w_hh.T, bias])
    dense.set_weights([state["linear.weight"].numpy().T, state["linear.bias"].numpy()])

    converter = tf.lite.TFLiteConverter.from_keras_model(model)
    tflite = converter.convert()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(tflite)

    # The same frames through resemblyzer's torch model and through the TFLite file must agree.
    rng = np.random.default_rng(0)
    samples = check_samples if check_samples is not None else rng.normal(scale=0.05, size=SAMPLE_RATE)
    frames = power_frames(samples)
    encoder = resemblyzer.VoiceEncoder("cpu", verbose=False)
    with torch.no_grad():
        mels = torch.from_numpy((frames @ mel.T)[None].astype(np.float32))
        reference = encoder(mels).numpy()[0]
    interpreter = tf.lite.Interpreter(model_path=str(out))
    interpreter.allocate_tensors()
    interpreter.set_tensor(interpreter.get_input_details()[0]["index"], frames[None].astype(np.float32))
    interpreter.invoke()
    ours = interpreter.get_tensor(interpreter.get_output_details()[0]["index"])[0]
    ours = ours / np.linalg.norm(ours)
    cosine = float(ours @ reference)
    if cosine < 0.999:
        raise RuntimeError(f"converted GE2E disagrees with resemblyzer's (cosine {cosine:.4f})")
    sidecar = {
        "format": SIDECAR_FORMAT,
        "encoder": "ge2e",
        "source": f"resemblyzer {getattr(resemblyzer, '__version__', '0.1.4')} pretrained.pt (Apache-2.0)",
        "source_sha256": hashlib.sha256(weights_path.read_bytes()).hexdigest(),
        "input": {"power_frames": PARTIAL_FRAMES, "n_fft": N_FFT, "hop": 160, "sample_rate": SAMPLE_RATE},
        "check_cosine_vs_torch": round(cosine, 6),
        "parameters": int(model.count_params()),
        "tflite_sha256": hashlib.sha256(tflite).hexdigest(),
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    out.with_suffix(".json").write_text(json.dumps(sidecar, indent=2) + "\n")
    return sidecar


if __name__ == "__main__":
    import sys

    print(json.dumps(convert(Path(sys.argv[1] if len(sys.argv) > 1 else "models/ge2e.tflite"))))
