"""Enrollment: the general model adapted to its wearer's voice, in numpy, on the device.

What an enrollment holds (all from the model's own embedding of each 1 s window, `Prediction.embedding`):

- per enrolled word, the embeddings of the wearer's takes; a window's match to a word is its cosine
  similarity to the nearest take, after subtracting a centre (the mean of the negatives bank where the
  model ships one, else of all the wearer's windows);
- per word, a calibrated onset ``tau``: the word's log-score is raised by ``boost * max(0, match - tau)``,
  then the scores are normalized again. ``tau`` is the lowest value at which the calibration negatives (the
  model's bank of other speakers' words, the wearer's free speech, the wearer's takes of the other words)
  are not accepted as that word more often than the general model accepts them, at the decision threshold;
  so the adaptation lifts the wearer's word where the model hesitated and never makes another word pass
  more often on those negatives;
- per word with at least `VERIFIER_MIN_TAKES` takes, a verifier: a logistic head (numpy, Newton's method)
  on the embedding and the general scores, the wearer's takes against every negative that is not the word;
  the word is demoted in a window whose head log-odds are below `VERIFIER`, so a window the general model
  takes for the word but that does not look like the wearer's take of it (another word, another voice's
  confusion) is not lifted into a command;
- a voice profile (the mean of the wearer's speaker embeddings) and its match threshold, for owner-only.

A word without takes keeps the general model's score. `fit` takes seconds at most (a few hundred
similarities per candidate onset, a few Newton steps per verifier: 5-6 s for 8 words on one x86 thread),
`adapt` a few dot products per window.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.errors import EnrollmentError

FloatArray = npt.NDArray[np.float32]
VERSION = 1
BOOST = 10.0
"""Log-score gain per unit of cosine similarity above the onset (chosen on the validation speakers, each
half against a bank of the other: docs/ENROLL.md)."""
DEMOTE = 10.0
"""Log-score loss per unit of cosine similarity below the gate (the gate and near-other levers, off)."""
MAX_FALSE = 0.01
"""The ``max_false`` lever (off by default): the false-accept rate on the bank's unknown windows to which
``unknown`` is risen. On the validation halves the rise cost the wearer recall wherever the bank accepted
more than this (a bank of other voices says little about the wearer's), so `VERIFIER` does the work."""
TAU_GRID: tuple[float, ...] = tuple(round(0.2 + 0.025 * i, 3) for i in range(33))  # 0.2 .. 1.0
SCORE_FLOOR = 1e-4
OFFSET_GRID: tuple[float, ...] = tuple(0.25 * i for i in range(25))  # 0 .. 6
VERIFIER = 0.0
"""Per enrolled word, the log-odds of its verifier below which the word is demoted (chosen on the
validation halves: docs/ENROLL.md)."""
VERIFIER_L2 = 1.0
"""L2 penalty of a word's verifier (logistic regression on the centred unit embedding and log-scores)."""
VERIFIER_POSITIVE_WEIGHT = 50.0
"""Each take counts this many times against one negative in its verifier's loss (5 takes against ~1000)."""
VERIFIER_OTHERS = 1.0
"""Weight of each of the bank's windows of a word among its verifier's positives (a take weighs
`VERIFIER_POSITIVE_WEIGHT`): with them the head learns the word as well as the wearer's way of saying it,
and a wearer whose held-out take differs from the few enrolled ones is not turned away (docs/ENROLL.md)."""
VERIFIER_ITERATIONS = 12
VERIFIER_MIN_TAKES = 3
"""A word gets a verifier only with this many takes (the guided flow's minimum): one or two takes make a
head that turns away the wearer's own word (measured: docs/ENROLL.md)."""
VERIFIER_MIN_BANK = 20
"""With ``verify_all``, a word with fewer than `VERIFIER_MIN_TAKES` takes gets a verifier from the bank's
windows of it (other speakers saying it) only when the bank holds at least this many."""
VOICE_FALSE_ACCEPT = 0.05
"""Owner-only's voice threshold is set where this share of the bank's other voices would pass ..."""
OWNER_MISS = 0.02
"""... unless that would reject more than this share of the wearer's own enrollment windows."""


def _normalize(x: npt.NDArray[Any]) -> FloatArray:
    x = np.asarray(x, dtype=np.float32)
    norms = np.linalg.norm(x, axis=-1, keepdims=True)
    unit: FloatArray = (x / np.maximum(norms, 1e-9)).astype(np.float32)
    return unit


@dataclass(frozen=True)
class Negatives:
    """Windows the adaptation must not accept more often: their embeddings and general-model scores."""

    embeddings: FloatArray
    """(n, d) model embeddings."""
    scores: FloatArray
    """(n, len(labels)) the general model's probabilities."""
    speakers: FloatArray | None = None
    """(n, d_voice) speaker embeddings of the same windows (for the owner-only threshold), if known."""
    labels: npt.NDArray[np.int64] | None = None
    """(n,) each window's true label (an index into the model's labels), if known: then a window of word w
    is no negative for w, and the unknown windows give the false-accept rate the fit holds (`max_false`)."""

    @classmethod
    def empty(cls, dim: int, labels: int) -> Negatives:
        return cls(np.zeros((0, dim), np.float32), np.zeros((0, labels), np.float32))

    def __len__(self) -> int:
        return int(self.embeddings.shape[0])


@dataclass(frozen=True)
class VoiceProfile:
    """The wearer's voice: a unit centroid of speaker embeddings and the match it takes to be them."""

    encoder: str
    """Which embedding: ``model`` (the keyword model's own) or a speaker encoder's name."""
    centroid: FloatArray
    threshold: float
    windows: int
    center: FloatArray | None = None
    """Subtracted before the cosine (the bank's mean voice), if any."""

    def match(self, speaker_embedding: npt.NDArray[Any]) -> float:
        """Cosine similarity of a window's speaker embedding to the wearer's centroid (-1..1)."""
        x = np.asarray(speaker_embedding, np.float32)
        if self.center is not None:
            x = x - self.center
        return float(_normalize(x) @ self.centroid)


@dataclass(frozen=True)
class WordModel:
    takes: FloatArray
    """(n, d) the takes' centred, unit embeddings."""
    tau: float
    head: FloatArray | None = None
    """The word's verifier (the ``verifier`` lever): logistic weights on `_head_features` and a bias; its
    log-odds say how much a window looks like the wearer's take of this word rather than anything else."""
    bar: float | None = None
    """The log-odds below which this word is demoted, where set per word (``loo_margin``: from the takes'
    leave-one-out log-odds); None: the enrollment's ``verifier``."""


@dataclass(frozen=True)
class Enrollment:
    """A fitted enrollment, as the daemon and `handd classify --enrollment` apply it."""

    model_sha256: str
    model_name: str
    labels: tuple[str, ...]
    threshold: float
    """The decision threshold the onsets were calibrated for."""
    center: FloatArray
    words: Mapping[str, WordModel]
    voice: VoiceProfile | None = None
    boost: float = BOOST
    created: str = ""
    info: Mapping[str, Any] = field(default_factory=dict)
    """Counts and calibration figures, for `handctl enroll --status`."""
    gate: float | None = None
    """An enrolled word is demoted in a window whose match to its nearest take is below this (None: off)."""
    own_other: FloatArray | None = None
    """(n, d) centred unit embeddings of the wearer's windows that are no command (free speech): an enrolled
    word is demoted in a window nearer to one of them than to the word's nearest take."""
    unknown_offset: float = 0.0
    """Added to ``unknown``'s log-score (calibrated on the bank's unknown windows: `fit`'s ``max_false``)."""
    demote: float = DEMOTE
    """Log-score loss per unit of cosine similarity below the gate (or behind a free-speech window)."""
    verifier: float | None = None
    """An enrolled word is demoted by ``demote`` per unit of its verifier's log-odds below this (None:
    off; a word without a head, fewer than `VERIFIER_MIN_TAKES` takes, is not)."""
    bank_heads: Mapping[str, FloatArray] = field(default_factory=dict)
    """Verifiers of the words without one of their own (no takes or too few: ``verify_all``), fitted on
    the bank's windows of the word against everything else; applied like the enrolled words' heads."""

    def adapt(self, scores: npt.NDArray[Any], embedding: npt.NDArray[Any]) -> FloatArray:
        """Adapted probabilities (in `labels` order) for one window."""
        adapted: FloatArray = self.adapt_many(
            np.asarray(scores, np.float32)[None, :], np.asarray(embedding, np.float32)[None, :]
        )[0]
        return adapted

    def adapt_many(self, scores: npt.NDArray[Any], embeddings: npt.NDArray[Any]) -> FloatArray:
        z = _normalize(np.asarray(embeddings, np.float32) - self.center)
        lifts = {
            word: _lift(self._matches(z, model.takes), model.tau, self._levers(), self._own_match(z))
            for word, model in self.words.items()
        }
        if self.verifier is not None:
            features = _head_features(z, scores)
            for word, model in self.words.items():
                if model.head is not None:
                    bar = self.verifier if model.bar is None else model.bar
                    lifts[word] = lifts[word] - self.demote * np.maximum(
                        0.0, bar - _head_logodds(features, model.head)
                    )
            for word, head in self.bank_heads.items():
                lifts[word] = lifts.get(word, 0.0) - self.demote * np.maximum(
                    0.0, self.verifier - _head_logodds(features, head)
                )
        return _apply(scores, lifts, self.labels, self.unknown_offset)

    def _levers(self) -> _Levers:
        return _Levers(self.boost, self.gate, self.demote)

    def required_confidence(
        self, match: float | None, threshold: float, bar: float | None, margin: float = 0.0
    ) -> float:
        """The confidence a window's top command needs at decision ``threshold`` with owner-only off, given
        its voice ``match`` to the wearer's profile (None: not measured) and the other-voice ``bar``
        (`DecisionSettings.other_voice_threshold`; None: off). Without a bar (or a voice profile), the
        threshold; with one, ``max(threshold, bar)`` for a voice that is not the wearer's (below the
        profile's threshold minus ``margin``) or that could not be told (fails towards no movement), the
        threshold for the wearer's. `handd.listen.decision.Decider` applies the same rule in the daemon
        (margin 0; a test keeps the two alike)."""
        matches = np.array([np.nan if match is None else match])
        return float(self.required_confidences(matches, threshold, bar, margin)[0])

    def required_confidences(
        self, matches: npt.NDArray[Any], threshold: float, bar: float | None, margin: float = 0.0
    ) -> npt.NDArray[np.float64]:
        """`required_confidence` for each of ``matches`` (NaN: not measured)."""
        matches = np.asarray(matches, np.float64)
        need = np.full(matches.shape, float(threshold))
        if bar is None or self.voice is None:
            return need
        wearer = matches >= self.voice.threshold - margin  # NaN compares false: the bar
        return np.where(wearer, need, max(float(threshold), bar))

    @staticmethod
    def _matches(z: FloatArray, takes: FloatArray) -> FloatArray:
        matches: FloatArray = (z @ takes.T).max(axis=1)
        return matches

    def _own_match(self, z: FloatArray) -> FloatArray | None:
        if self.own_other is None or not len(self.own_other):
            return None
        return self._matches(z, self.own_other)

    def adapt_scores(self, scores: Mapping[str, float], embedding: npt.NDArray[Any]) -> dict[str, float]:
        vector = np.array([float(scores.get(label, 0.0)) for label in self.labels], np.float32)
        adapted = self.adapt(vector, embedding)
        return {label: round(float(p), 4) for label, p in zip(self.labels, adapted, strict=True)}

    def summary(self) -> dict[str, Any]:
        """What `handctl enroll --status` and `handctl status` show."""
        return {
            "model": self.model_name,
            "created": self.created,
            "words": {word: int(model.takes.shape[0]) for word, model in self.words.items()},
            "voice_profile": self.voice is not None,
            **({"voice_encoder": self.voice.encoder} if self.voice else {}),
        }

    # ------------------------------------------------------------------------------------------ storage

    def to_payload(self) -> dict[str, Any]:
        return {
            "version": VERSION,
            "created": self.created,
            "model": {"name": self.model_name, "sha256": self.model_sha256},
            "labels": list(self.labels),
            "threshold": self.threshold,
            "boost": self.boost,
            "gate": self.gate,
            "demote": self.demote,
            "unknown_offset": self.unknown_offset,
            "verifier": self.verifier,
            **(
                {"bank_heads": {w: _floats(h) for w, h in self.bank_heads.items()}} if self.bank_heads else {}
            ),
            "own_other": None if self.own_other is None else [_floats(row) for row in self.own_other],
            "center": _floats(self.center),
            "words": {
                word: {
                    "tau": model.tau,
                    "takes": [_floats(row) for row in model.takes],
                    **({} if model.head is None else {"head": _floats(model.head)}),
                    **({} if model.bar is None else {"bar": model.bar}),
                }
                for word, model in self.words.items()
            },
            "voice": None
            if self.voice is None
            else {
                "encoder": self.voice.encoder,
                "centroid": _floats(self.voice.centroid),
                "threshold": self.voice.threshold,
                "windows": self.voice.windows,
                "center": None if self.voice.center is None else _floats(self.voice.center),
            },
            "info": dict(self.info),
        }

    @classmethod
    def from_payload(cls, payload: Mapping[str, Any], path: str = "enrollment") -> Enrollment:
        """The enrollment a stored payload describes; `EnrollmentError` when it does not hold together."""
        try:
            if payload["version"] != VERSION:
                raise EnrollmentError(path, f"enrollment version {payload['version']} is not {VERSION}")
            labels = tuple(str(label) for label in payload["labels"])
            center = np.asarray(payload["center"], np.float32)
            words = {}
            for word, entry in dict(payload["words"]).items():
                if word not in labels or word == "unknown":
                    raise EnrollmentError(path, f"word {word!r} is not one of the model's commands")
                takes = np.asarray(entry["takes"], np.float32)
                if takes.ndim != 2 or takes.shape[1] != center.shape[0] or takes.shape[0] == 0:
                    raise EnrollmentError(path, f"word {word!r}: takes do not fit the embedding")
                head = None
                if entry.get("head") is not None:
                    head = np.asarray(entry["head"], np.float32)
                    if head.shape != (center.shape[0] + len(labels) + 1,):
                        raise EnrollmentError(path, f"word {word!r}: verifier does not fit the embedding")
                bar = entry.get("bar")
                words[word] = WordModel(
                    _normalize(takes), float(entry["tau"]), head, None if bar is None else float(bar)
                )
            voice = None
            if payload.get("voice") is not None:
                entry = payload["voice"]
                voice = VoiceProfile(
                    str(entry["encoder"]),
                    _normalize(np.asarray(entry["centroid"], np.float32)),
                    float(entry["threshold"]),
                    int(entry["windows"]),
                    None if entry.get("center") is None else np.asarray(entry["center"], np.float32),
                )
            own_other = None
            if payload.get("own_other") is not None:
                own_other = np.asarray(payload["own_other"], np.float32).reshape(-1, center.shape[0])
                own_other = _normalize(own_other)
            bank_heads = {}
            for word, values in dict(payload.get("bank_heads") or {}).items():
                if word not in labels or word == "unknown":
                    raise EnrollmentError(path, f"verifier {word!r} is not one of the model's commands")
                head = np.asarray(values, np.float32)
                if head.shape != (center.shape[0] + len(labels) + 1,):
                    raise EnrollmentError(path, f"word {word!r}: verifier does not fit the embedding")
                bank_heads[word] = head
            gate = payload.get("gate")
            verifier = payload.get("verifier")
            if bank_heads and verifier is None:
                raise EnrollmentError(path, "bank verifiers without a verifier threshold")
            return cls(
                bank_heads=bank_heads,
                verifier=None if verifier is None else float(verifier),
                gate=None if gate is None else float(gate),
                demote=float(payload.get("demote", DEMOTE)),
                unknown_offset=float(payload.get("unknown_offset", 0.0)),
                own_other=own_other,
                model_sha256=str(payload["model"]["sha256"]),
                model_name=str(payload["model"].get("name", "")),
                labels=labels,
                threshold=float(payload["threshold"]),
                center=center,
                words=words,
                voice=voice,
                boost=float(payload["boost"]),
                created=str(payload.get("created", "")),
                info=dict(payload.get("info", {})),
            )
        except (KeyError, TypeError, ValueError, AttributeError) as error:
            raise EnrollmentError(path, f"enrollment payload lacks or mangles {error}") from None


def _floats(values: npt.NDArray[Any]) -> list[float]:
    return [round(float(v), 6) for v in np.asarray(values).reshape(-1)]


@dataclass(frozen=True)
class _Levers:
    boost: float
    gate: float | None
    demote: float


def _lift(
    match: FloatArray, tau: float, levers: _Levers, own_match: FloatArray | None
) -> npt.NDArray[np.float64]:
    """What an enrolled word's log-score gains (or loses) in each window, from its nearest-take match."""
    lift = levers.boost * np.maximum(0.0, match.astype(np.float64) - tau)
    if levers.gate is not None:
        lift -= levers.demote * np.maximum(0.0, levers.gate - match)
    if own_match is not None:
        lift -= levers.demote * np.maximum(0.0, own_match - match)
    return lift


def _head_features(z: FloatArray, scores: npt.NDArray[Any]) -> FloatArray:
    """A verifier's input: the centred unit embedding and the general model's log-scores (scaled to
    about the embedding's range)."""
    logs = np.log(np.clip(np.asarray(scores, np.float32), SCORE_FLOOR, 1.0)) / 10.0
    features: FloatArray = np.hstack([z, logs]).astype(np.float32)
    return features


def _head_logodds(features: FloatArray, head: FloatArray) -> npt.NDArray[np.float64]:
    logodds: npt.NDArray[np.float64] = features.astype(np.float64) @ head[:-1] + float(head[-1])
    return logodds


def _fit_head(
    features: FloatArray,
    positive: npt.NDArray[np.bool_],
    l2: float,
    weight: npt.NDArray[np.float64],
    loo: int = 0,
) -> tuple[FloatArray, npt.NDArray[np.float64]]:
    """Weighted L2 logistic regression by Newton's method (a few iterations of a (d+1)-square solve):
    the takes (weighted) against the negatives. numpy only; about 0.1-0.3 s a word for d = 777.

    Also the leave-one-out log-odds of the first ``loo`` rows: one Newton step from the fit without the
    row, by Sherman-Morrison on the fit's Hessian (eta_-i = eta_i + c_i (s_i - y_i) q_i / (1 - a_i q_i),
    q_i = x_i' H^-1 x_i, a_i = c_i s_i (1 - s_i)): what a new take like it would score, without refitting."""
    x = np.hstack([features.astype(np.float64), np.ones((len(features), 1))])
    y = positive.astype(np.float64)
    penalty = np.full(x.shape[1], l2)
    penalty[-1] = 1e-6  # the bias is not shrunk
    theta = np.zeros(x.shape[1])
    for _ in range(VERIFIER_ITERATIONS):
        s = 1.0 / (1.0 + np.exp(-np.clip(x @ theta, -30.0, 30.0)))
        gradient = x.T @ (weight * (s - y)) + penalty * theta
        hessian = (x * (weight * s * (1.0 - s))[:, None]).T @ x
        hessian[np.diag_indices_from(hessian)] += penalty
        step = np.linalg.solve(hessian, gradient)
        theta -= step
        if float(np.abs(step).max()) < 1e-4:
            break
    head: FloatArray = theta.astype(np.float32)
    held = np.zeros(0)
    if loo:
        eta = x[:loo] @ theta
        s = 1.0 / (1.0 + np.exp(-np.clip(eta, -30.0, 30.0)))
        p = 1.0 / (1.0 + np.exp(-np.clip(x @ theta, -30.0, 30.0)))
        hessian = (x * (weight * p * (1.0 - p))[:, None]).T @ x
        hessian[np.diag_indices_from(hessian)] += penalty
        q = np.einsum("ij,ji->i", x[:loo], np.linalg.solve(hessian, x[:loo].T))
        a = weight[:loo] * s * (1.0 - s)
        held = eta + weight[:loo] * (s - y[:loo]) * q / np.maximum(1.0 - a * q, 1e-9)
    return head, held


def _apply(
    scores: npt.NDArray[Any],
    lifts: Mapping[str, npt.NDArray[np.float64]],
    labels: Sequence[str],
    unknown_offset: float,
    unknown_label: str = "unknown",
) -> FloatArray:
    logits = np.log(np.clip(np.asarray(scores, np.float64), SCORE_FLOOR, 1.0))
    for word, lift in lifts.items():
        logits[:, labels.index(word)] += lift
    if unknown_offset:
        logits[:, labels.index(unknown_label)] += unknown_offset
    logits -= logits.max(axis=1, keepdims=True)
    probs = np.exp(logits)
    adapted: FloatArray = (probs / probs.sum(axis=1, keepdims=True)).astype(np.float32)
    return adapted


def _decide(probs: npt.NDArray[Any], threshold: float, unknown: int) -> npt.NDArray[np.int64]:
    top = np.argmax(probs, axis=1)
    confident = probs[np.arange(len(top)), top] >= threshold
    return np.where(confident, top, unknown).astype(np.int64)


def fit(
    takes: Mapping[str, Sequence[npt.NDArray[Any]]],
    *,
    labels: Sequence[str],
    model_sha256: str,
    model_name: str = "",
    threshold: float = 0.7,
    take_scores: Mapping[str, Sequence[npt.NDArray[Any]]] | None = None,
    other_speech: Sequence[npt.NDArray[Any]] = (),
    other_scores: Sequence[npt.NDArray[Any]] = (),
    bank: Negatives | None = None,
    voice_windows: Sequence[npt.NDArray[Any]] = (),
    voice_encoder: str = "model",
    boost: float = BOOST,
    unknown_label: str = "unknown",
    center_on: str = "wearer",
    gate: float | None = None,
    demote_near_other: bool = False,
    demote: float = DEMOTE,
    max_false: float | None = None,
    verifier: float | None = VERIFIER,
    verifier_l2: float = VERIFIER_L2,
    verifier_others: float = VERIFIER_OTHERS,
    verify_all: bool = False,
    bank_weight: float = 1.0,
    verify_few: bool = True,
    hard_negatives: Negatives | None = None,
    loo_margin: float | None = None,
    loo_max: float = 2.0,
) -> Enrollment:
    """An enrollment from the wearer's takes (word -> embeddings) and what calibrates it.

    ``take_scores`` (the general model's probabilities of the same takes) and ``other_speech`` /
    ``other_scores`` (the wearer's windows that are no command: free speech, other words) join the
    ``bank`` as calibration negatives. ``voice_windows`` are speaker embeddings of the wearer (the model's
    embeddings when ``voice_encoder`` is ``model``); with them the enrollment gets a voice profile whose
    threshold lets `VOICE_FALSE_ACCEPT` of the bank's other voices through (without a bank: the lowest
    leave-one-out match of the wearer's own windows).

    Levers (docs/ENROLL.md measures each): ``gate`` demotes an enrolled word in windows whose match to its
    nearest take is below it; ``demote_near_other`` demotes it in windows nearer to one of the wearer's
    non-command windows than to its nearest take; ``max_false`` raises ``unknown`` until no more than that
    share of the bank's unknown windows (and the wearer's other speech) is accepted as a command;
    ``verifier`` fits each enrolled word a logistic head (its takes against every calibration negative
    that is not that word) and demotes the word in a window whose head log-odds are below it; with
    ``verifier_others`` the bank's windows of the word join its positives at that weight each. With
    ``verify_all`` a command word without a head of its own and with at least `VERIFIER_MIN_BANK` bank
    windows gets one from the bank: its windows there (each weighing ``bank_weight``) against every other
    negative, plus ``hard_negatives`` if given (e.g. synthetic near-words, for these heads only); with
    ``verify_few`` words with one or two takes too, their takes among the positives. With ``loo_margin``
    each enrolled word's bar is ``loo_margin`` below the lowest leave-one-out log-odds of its takes (at
    most ``loo_max``) instead of ``verifier``. (The other-voice bar is no fit option but a decision policy,
    `DecisionSettings.other_voice_threshold`: `Enrollment.required_confidence`.)
    """
    started = time.perf_counter()
    labels = tuple(labels)
    unknown = labels.index(unknown_label)
    words = {w: np.asarray(list(v), np.float32) for w, v in takes.items() if len(v)}
    for word in words:
        if word not in labels or word == unknown_label:
            raise EnrollmentError("enrollment", f"{word!r} is not one of the model's commands")
    if not words:
        raise EnrollmentError("enrollment", "no takes of any command word")
    dim = next(iter(words.values())).shape[1]
    n_labels = len(labels)
    own_other = np.asarray(list(other_speech), np.float32).reshape(-1, dim)
    everything = np.concatenate([*words.values(), own_other])
    bank = bank if bank is not None and len(bank) else None
    if center_on == "bank" and bank is not None:
        center = bank.embeddings.mean(axis=0).astype(np.float32)
    else:
        center = everything.mean(axis=0).astype(np.float32)

    # Calibration negatives, per word: the bank, the wearer's other speech, the wearer's other words.
    # ``neg_label``: a negative's true label where known (-1: some other speech), ``neg_own``: its row in
    # the wearer's other speech (-1: none), so its match to the other speech leaves itself out.
    neg_e, neg_p, neg_label, neg_own = [], [], [], []
    if bank is not None:
        neg_e.append(bank.embeddings)
        neg_p.append(bank.scores)
        known = bank.labels is not None and len(bank.labels) == len(bank)
        neg_label.append(np.asarray(bank.labels, np.int64) if known else np.full(len(bank), -1, np.int64))
        neg_own.append(np.full(len(bank), -1, np.int64))
    if len(own_other) and len(other_scores) == len(own_other):
        neg_e.append(own_other)
        neg_p.append(np.asarray(list(other_scores), np.float32).reshape(-1, n_labels))
        neg_label.append(np.full(len(own_other), unknown, np.int64))
        neg_own.append(np.arange(len(own_other)))
    if take_scores is not None:
        for word, embeddings in words.items():
            scored = np.asarray(list(take_scores.get(word, ())), np.float32).reshape(-1, n_labels)
            if len(scored) == len(embeddings):
                neg_e.append(embeddings)
                neg_p.append(scored)
                neg_label.append(np.full(len(embeddings), labels.index(word), np.int64))
                neg_own.append(np.full(len(embeddings), -1, np.int64))
    negatives_e = np.concatenate(neg_e) if neg_e else np.zeros((0, dim), np.float32)
    negatives_p = np.concatenate(neg_p) if neg_p else np.zeros((0, n_labels), np.float32)
    negatives_label = np.concatenate(neg_label) if neg_label else np.zeros(0, np.int64)
    negatives_own = np.concatenate(neg_own) if neg_own else np.zeros(0, np.int64)
    bank_rows = np.arange(len(negatives_label)) < (len(bank) if bank is not None else 0)

    models = {word: WordModel(_normalize(e - center), 1.0) for word, e in words.items()}
    own_units = _normalize(own_other - center) if demote_near_other and len(own_other) else None
    levers = _Levers(boost, gate, demote)
    z = _normalize(negatives_e - center) if len(negatives_e) else negatives_e
    own_match = None
    if own_units is not None:
        similarity = z @ own_units.T
        rows = np.flatnonzero(negatives_own >= 0)
        similarity[rows, negatives_own[rows]] = -np.inf  # leave the window itself out
        own_match = similarity.max(axis=1) if own_units.shape[0] > 1 else None
        if own_match is not None:
            own_match = np.where(np.isfinite(own_match), own_match, -1.0).astype(np.float32)
    # With ``max_false``: first the rise of unknown that holds the general model to that false-accept rate
    # on the bank's unknown windows; the onsets are then calibrated on top of it (no more negatives than the
    # risen general model accepts), so the lifts win back the wearer's words and not the others'.
    offset = 0.0
    calibration: dict[str, Any] = {}
    unknown_rows = negatives_label == unknown
    if max_false is not None and unknown_rows.any():
        for candidate in OFFSET_GRID:
            offset = candidate
            probs = _apply(negatives_p[unknown_rows], {}, labels, offset, unknown_label)
            false = float(np.mean(_decide(probs, threshold, unknown) != unknown))
            if false <= max_false:
                break
        calibration["unknown_offset"] = {"offset": offset, "false_accepted_by_model": round(false, 4)}
    base = _apply(negatives_p, {}, labels, offset, unknown_label) if len(negatives_p) else negatives_p
    baseline = _decide(base, threshold, unknown) if len(negatives_p) else np.zeros(0, np.int64)
    for word in words:
        column = labels.index(word)
        keep = negatives_label != column  # a take (or bank window) of this word is no negative for it
        allowed = int(np.sum(baseline[keep] == column))
        match = (z[keep] @ models[word].takes.T).max(axis=1) if keep.any() else np.zeros(0, np.float32)
        own = own_match[keep] if own_match is not None else None
        chosen = 1.0
        for tau in TAU_GRID:  # lowest onset (largest lift) that accepts no negative more often
            lift = _lift(match, tau, levers, own)
            probs = _apply(negatives_p[keep], {word: lift}, labels, offset, unknown_label)
            if int(np.sum(_decide(probs, threshold, unknown) == column)) <= allowed:
                chosen = tau
                break
        head, bar = None, None
        if verifier is not None and keep.any() and len(models[word].takes) >= VERIFIER_MIN_TAKES:
            # the word's verifier: its takes against every negative that is not this word
            takes_p = _take_probabilities(take_scores, word, len(models[word].takes), n_labels)
            n_takes = len(models[word].takes)
            others = np.zeros(0, np.int64)
            if verifier_others > 0:  # other speakers' windows of the word (the bank's), as weak positives
                others = np.flatnonzero((negatives_label == column) & bank_rows)
            features = _head_features(
                np.concatenate([models[word].takes, z[others], z[keep]]),
                np.concatenate([takes_p, negatives_p[others], negatives_p[keep]]),
            )
            positive = np.arange(len(features)) < n_takes + len(others)
            weight = np.ones(len(features))
            weight[:n_takes] = VERIFIER_POSITIVE_WEIGHT
            weight[n_takes : n_takes + len(others)] = verifier_others
            loo = n_takes if loo_margin is not None else 0
            head, held = _fit_head(features, positive, verifier_l2, weight, loo)
            if loo_margin is not None:
                bar = round(min(loo_max, float(held.min()) - loo_margin), 3)
                calibration.setdefault("verifier_bars", {})[word] = bar
        models[word] = WordModel(models[word].takes, chosen, head, bar)
        calibration[word] = {"tau": chosen, "negatives": int(keep.sum()), "accepted_by_model": allowed}

    bank_heads: dict[str, FloatArray] = {}
    if verify_all and verifier is not None and bank is not None:
        hard_z, hard_p = np.zeros((0, dim), np.float32), np.zeros((0, n_labels), np.float32)
        if hard_negatives is not None and len(hard_negatives):
            hard_z = _normalize(hard_negatives.embeddings - center)
            hard_p = hard_negatives.scores
        for column, word in enumerate(labels):
            if word == unknown_label or (word in models and models[word].head is not None):
                continue
            if word in models and not verify_few:
                continue  # one or two takes: the lift alone (a head from them turns the wearer away)
            others = np.flatnonzero((negatives_label == column) & bank_rows)
            if len(others) < VERIFIER_MIN_BANK:
                continue
            own = models[word].takes if word in models else np.zeros((0, dim), np.float32)
            own_p = _take_probabilities(take_scores, word, len(own), n_labels)
            keep = np.flatnonzero(negatives_label != column)
            features = _head_features(
                np.concatenate([own, z[others], z[keep], hard_z]),
                np.concatenate([own_p, negatives_p[others], negatives_p[keep], hard_p]),
            )
            positive = np.arange(len(features)) < len(own) + len(others)
            weight = np.where(positive, bank_weight, 1.0)
            bank_heads[word] = _fit_head(features, positive, verifier_l2, weight)[0]
        calibration["bank_heads"] = sorted(bank_heads)

    voice = None
    if len(voice_windows):
        voice = _voice_profile(np.asarray(list(voice_windows), np.float32), voice_encoder, bank)
    info = {
        "takes": {word: int(e.shape[0]) for word, e in words.items()},
        "other_speech_windows": len(own_other),
        "bank": len(bank) if bank is not None else 0,
        "calibration": calibration,
        "fit_s": round(time.perf_counter() - started, 3),
    }
    return Enrollment(
        model_sha256,
        model_name,
        labels,
        threshold,
        center,
        models,
        voice=voice,
        boost=boost,
        created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        info=info,
        gate=gate,
        own_other=own_units,
        unknown_offset=offset,
        demote=demote,
        verifier=verifier,
        bank_heads=bank_heads,
    )


def _take_probabilities(
    take_scores: Mapping[str, Sequence[npt.NDArray[Any]]] | None, word: str, n: int, n_labels: int
) -> FloatArray:
    """The general model's scores of a word's takes; without them, flat scores (the verifier then leans on
    the embedding alone)."""
    scored = np.asarray(list((take_scores or {}).get(word, ())), np.float32).reshape(-1, n_labels)
    if len(scored) == n:
        return scored
    return np.full((n, n_labels), 1.0 / n_labels, np.float32)


def _voice_profile(windows: FloatArray, encoder: str, bank: Negatives | None) -> VoiceProfile:
    others = None
    if bank is not None:
        others = bank.speakers if encoder != "model" else bank.embeddings
    center = others.mean(axis=0).astype(np.float32) if others is not None and len(others) else None
    shifted = windows - center if center is not None else windows
    own = _normalize(shifted)
    centroid = _normalize(own.mean(axis=0))
    profile = VoiceProfile(encoder, centroid, 0.0, len(own), center)
    # The wearer first: the threshold never rejects more than OWNER_MISS of the wearer's own windows (each
    # matched against the centroid of the others, leave-one-out); within that, it lets VOICE_FALSE_ACCEPT
    # of the bank's other voices through.
    own_floor = -1.0
    if len(own) > 1:
        loo = [float(own[i] @ _normalize(np.delete(own, i, axis=0).mean(axis=0))) for i in range(len(own))]
        own_floor = float(np.quantile(loo, OWNER_MISS))
    if others is not None and len(others):
        matches = np.array([profile.match(other) for other in others])
        threshold = min(float(np.quantile(matches, 1.0 - VOICE_FALSE_ACCEPT)), own_floor)
    else:
        threshold = own_floor
    return dataclasses.replace(profile, threshold=round(threshold, 4))
