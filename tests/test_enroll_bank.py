"""The enrollment calibration banks (models/*.bank.npz) belong to their models (issue 15).

A bank holds the model's embeddings and scores of the validation speakers' clips; an enrollment is
calibrated on it, so a bank made with another network is meaningless. Every shipped bank must carry its
shipped model's sha256, and every model enrollment runs on (the default model, any model with an embedding
output, the kws model) must ship one: replacing a model without `handd eval enroll --write-bank` fails here.
"""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from handd.errors import EnrollmentError
from handd.listen.classifier import DEFAULT_MODEL, LABELS, sha256_of
from handd.listen.wearer import BANK_FORMAT, bank_path, load_bank

MODELS = Path(__file__).resolve().parent.parent / "models"
BANKS = sorted(MODELS.glob("*.bank.npz"))


def enrollable() -> list[Path]:
    models = {DEFAULT_MODEL.resolve(), (MODELS / "kws.tflite").resolve()}
    for sidecar in MODELS.glob("*.json"):
        described = json.loads(sidecar.read_text())
        if isinstance(described.get("embedding"), dict):
            models.add(sidecar.with_suffix(".tflite").resolve())
    return sorted(m for m in models if m.is_file())


def test_banks_are_shipped() -> None:
    assert BANKS, "no models/*.bank.npz"


@pytest.mark.parametrize("model", enrollable(), ids=lambda p: p.name)
def test_every_enrollable_model_ships_its_own_bank(model: Path) -> None:
    bank = bank_path(model)
    assert bank.is_file(), f"{model.name} has no {bank.name}: handd eval enroll --model {model} --write-bank"
    with np.load(bank, allow_pickle=False) as data:
        assert str(data["format"]) == BANK_FORMAT
        assert str(data["model_sha256"]) == sha256_of(model), (
            f"{bank.name} was made for another {model.name}: handd eval enroll --write-bank {bank}"
        )
        sidecar = json.loads(model.with_suffix(".json").read_text())
        assert str(data["model_sha256"]) == sidecar["tflite_sha256"]
        n = int(data["clips"])
        assert data["embeddings"].shape[0] == data["scores"].shape[0] == data["labels"].shape[0] == n
        assert data["scores"].shape[1] == len(LABELS) and set(np.unique(data["labels"])) <= set(
            range(len(LABELS))
        )
        if isinstance(sidecar.get("embedding"), dict):
            assert data["embeddings"].shape[1] == sidecar["embedding"]["size"]


@pytest.mark.parametrize("bank", BANKS, ids=lambda p: p.name)
def test_no_bank_without_its_model(bank: Path) -> None:
    model = MODELS / bank.name.replace(".bank.npz", ".tflite")
    assert model.is_file()
    with np.load(bank, allow_pickle=False) as data:
        assert str(data["model_sha256"]) == sha256_of(model)


def test_a_bank_for_another_model_or_a_broken_one_is_refused(tmp_path: Path) -> None:
    model = SimpleNamespace(model_path=tmp_path / "m.tflite", sha256="a" * 64)
    assert load_bank(model) is None  # type: ignore[arg-type]  # none shipped: none used
    fields = {
        "format": np.array(BANK_FORMAT),
        "embeddings": np.zeros((3, 4), np.float16),
        "scores": np.full((3, len(LABELS)), 1 / len(LABELS), np.float16),
        "labels": np.array([0, 8, 8], np.int8),
        "clips": np.array(3),
    }
    np.savez(bank_path(model.model_path), model_sha256=np.array("a" * 64), **fields)
    good = load_bank(model)  # type: ignore[arg-type]
    assert good is not None and good.labels is not None and list(good.labels) == [0, 8, 8]
    np.savez(bank_path(model.model_path), model_sha256=np.array("b" * 64), **fields)
    with pytest.raises(EnrollmentError, match="made for model sha256 bbbbbbbbbbbb"):
        load_bank(model)  # type: ignore[arg-type]
    bank_path(model.model_path).write_bytes(b"PK\x03\x04 not a bank")
    with pytest.raises(EnrollmentError, match="unreadable"):
        load_bank(model)  # type: ignore[arg-type]
