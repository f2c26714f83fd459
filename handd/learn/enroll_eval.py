"""`handd eval enroll DIR`: what enrollment does for each test speaker, and how well owner-only tells voices.

Protocol (issue 15), on the test speakers of the speaker-disjoint split (`data.split_speakers`) only:

- a speaker qualifies for k takes when they have at least k + 1 takes of some command word; they enrol on
  k takes of each such word (drawn ``reps`` times with different seeds), plus up to ``free_clips`` of their
  own other-word clips as the "free speech" a guided enrollment records;
- owner recall: their other takes of the enrolled words, before (general model) and after (enrollment),
  a take counting when its word is the top label at the decision threshold; after enrollment, as the daemon
  decides with owner-only off, a window whose voice match is below the voice profile's threshold needs the
  other-voice bar (`DecisionSettings.other_voice_threshold`, `VOICE_BAR`) instead;
- unknown accepted: every test clip of another word (everyone's, the owner's free-speech clips excepted)
  accepted as a command, before and after; the owner's commands of words they have too few takes of to
  enrol (``unenrolled``), before and after: a lever that touches words without takes must keep them;
- owner-only: the voice profile from the enrollment takes and free speech, its threshold set on the bank
  (`enrollment.VOICE_FALSE_ACCEPT`); other test speakers' command clips accepted with and without it, and
  the owner's recall with it; the voice-match equal error rate (owner's held-out clips against every other
  test speaker's clips), for each speaker encoder measured.

The calibration bank is the validation speakers' clips (`write_bank` writes it beside the model, where the
daemon finds it), so no number here comes from a speaker the enrollment was calibrated or tuned on.
Speaker encoders: ``model`` (the keyword model's own embedding) and ``ge2e`` (resemblyzer's GE2E d-vector
converted to TFLite, `handd.listen.speaker`, exactly as the daemon runs it; its bank voices are a seeded
subset of the validation clips).
"""

from __future__ import annotations

import hashlib
import json
import sys
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from handd.errors import HanddError
from handd.learn.data import COMMANDS, Clip, load_folder
from handd.listen import wavfile
from handd.listen.classifier import DEFAULT_MODEL, LABELS, Classifier
from handd.listen.decision import DecisionSettings
from handd.listen.enrollment import Enrollment, Negatives, fit
from handd.listen.wearer import BANK_FORMAT, bank_path

UNKNOWN = LABELS.index("unknown")
THRESHOLD = 0.7
KS = (1, 2, 3, 4, 5)
SHIPPED = "shipped"
SYNTHETIC = "synthetic_negatives"
"""A lever key, no `enrollment.fit` option: ``bank`` adds the synthetic near-words (`synthetic_clips`) to
the bank as unknown windows; ``heads`` gives them to the verifiers of words without takes only."""
VOICE_BAR = DecisionSettings().other_voice_threshold
"""The other-voice bar every row is decided with unless a lever says otherwise: the daemon's default
(`decision.other_voice_threshold`), so the default rows describe what the daemon does."""
BAR = "voice_bar"
"""A lever key, no `enrollment.fit` option: the other-voice bar (None: off, the decision before
session 10)."""
BAR_MARGIN = "voice_bar_margin"
"""A lever key: how far below the voice profile's threshold the bar starts (negative: above it; the daemon
uses 0)."""
OFF = {"verifier": None, "verifier_others": 0.0, "max_false": None, "gate": None, "demote_near_other": False}
RISE = {**OFF, "boost": 20.0, "max_false": 0.01}  # the default until the verifier: boost 20, unknown risen
LEVERS: dict[str, dict[str, Any]] = {
    SHIPPED: {},  # `enrollment.fit`'s defaults: what the daemon and `handd enroll` do
    "prototypes": {**OFF, "boost": 10.0},  # the first version: lift only, the general model's rate
    "no-false-target": {**OFF, "boost": 20.0},
    "rise-1": RISE,
    "false-0.5": {**RISE, "max_false": 0.005},
    "gate-0.4": {**RISE, "gate": 0.4},
    "near-other": {**RISE, "demote_near_other": True},
    "verifier": {**RISE, "verifier": 0.0},  # the rise with a verifier per word
    "verifier-1": {**RISE, "verifier": 1.0},
    "verifier--1": {**RISE, "verifier": -1.0},
    "verifier-2": {**RISE, "verifier": 2.0},
    "prototypes-verifier": {**OFF, "boost": 10.0, "verifier": 0.0},  # the first verifier: takes only
    "boost20-verifier": {**OFF, "boost": 20.0, "verifier": 0.0},
    "prototypes-verifier-1": {**OFF, "boost": 10.0, "verifier": 1.0},
    "prototypes-verifier-2": {**OFF, "boost": 10.0, "verifier": 2.0},
    "verifier-others": {**OFF, "boost": 10.0, "verifier": 0.0, "verifier_others": 1.0},  # the default
    "verifier-others-5": {**OFF, "boost": 10.0, "verifier": 0.0, "verifier_others": 5.0},
    # session 9 (issue 15's unknown accepted): a head for every word, synthetic near-words, per-word bars
    "verify-all": {"verify_all": True},  # a head for each word with < 3 takes, from the bank's windows
    "verify-all-5": {"verify_all": True, "bank_weight": 5.0},
    "verify-unenrolled": {"verify_all": True, "verify_few": False},  # only words without takes
    "verify-unenrolled-5": {"verify_all": True, "verify_few": False, "bank_weight": 5.0},
    "hard-negatives": {SYNTHETIC: "bank"},  # the bank + synthetic near-words as unknowns
    "hard-negatives-verify-all": {SYNTHETIC: "bank", "verify_all": True},
    "hard-negatives-verify-all-5": {SYNTHETIC: "bank", "verify_all": True, "bank_weight": 5.0},
    "hard-negatives-unenrolled": {SYNTHETIC: "heads", "verify_all": True, "verify_few": False},
    "hard-negatives-unenrolled-5": {
        SYNTHETIC: "heads",
        "verify_all": True,
        "verify_few": False,
        "bank_weight": 5.0,
    },
    "hard-negatives-unenrolled-20": {
        SYNTHETIC: "heads",
        "verify_all": True,
        "verify_few": False,
        "bank_weight": 20.0,
    },
    "loo-1": {"loo_margin": 1.0, "loo_max": 2.0},  # each word's bar 1 below its takes' leave-one-out
    "loo-0.5": {"loo_margin": 0.5, "loo_max": 1.0},
    "loo-floor": {"loo_margin": 1.0, "loo_max": 0.0},  # only ever lowers the bar
    # session 10: the voice-dependent bar (a soft owner-only, for owner-only off): a window whose voice match
    # is below the owner-only threshold (minus a margin) needs this confidence to move the hand; 0.99 is now
    # the daemon's default (`VOICE_BAR`), so `shipped` has it and `voice-bar-off` is the decision before
    "voice-bar-off": {BAR: None},
    "voice-bar-0.9": {BAR: 0.9},
    "voice-bar-0.95": {BAR: 0.95},
    "voice-bar-0.99": {BAR: 0.99},
    "voice-bar-0.999": {BAR: 0.999},
    "voice-bar-0.99-below-0.1": {BAR: 0.99, BAR_MARGIN: 0.1},  # from 0.1 below it
    "voice-bar-0.99-above-0.1": {BAR: 0.99, BAR_MARGIN: -0.1},  # from 0.1 above it
}
"""`enrollment.fit` options measured against each other (``handd eval enroll --lever NAME``; `SYNTHETIC`,
`BAR` and `BAR_MARGIN` are keys of their own)."""


@dataclass
class Table:
    """Every clip of the chosen splits, with the model's scores and embeddings (and speaker vectors)."""

    clips: list[Clip]
    scores: npt.NDArray[np.float32]
    embeddings: npt.NDArray[np.float32]
    voices: dict[str, npt.NDArray[np.float32]]
    """encoder name -> (n, d) speaker embeddings (``model`` is `embeddings`)."""

    def labels(self) -> npt.NDArray[np.int64]:
        return np.array([LABELS.index(c.label) for c in self.clips], np.int64)

    def speakers(self) -> npt.NDArray[Any]:
        return np.array([c.speaker for c in self.clips], object)

    def subset(self, rows: npt.NDArray[np.bool_]) -> Table:
        """The table's clips where ``rows`` is true (speaker vectors only where they cover every clip)."""
        index = np.flatnonzero(rows)
        voices = {name: v[index] for name, v in self.voices.items() if len(v) == len(self.clips)}
        return Table([self.clips[i] for i in index], self.scores[index], self.embeddings[index], voices)


def speaker_fold(speaker: str) -> int:
    """0 or 1: the validation speakers' two halves (by a hash of the name, so any reader agrees)."""
    return hashlib.sha1(speaker.encode()).digest()[0] % 2


def validation_folds(
    val: Table,
    reps: int,
    options: Mapping[str, Any] | None = None,
    lever: str = SHIPPED,
    encoders: Sequence[str] | None = None,
    free_clips: int = 6,
    extra: Table | None = None,
) -> list[dict[str, Any]]:
    """The protocol on the validation speakers, where levers are chosen: each half of them enrols and is
    tested against a bank of the other half (plus ``extra``, windows of no speaker: synthetic
    near-words), so no figure counts a window the calibration (or a verifier) was fitted on."""
    folds = np.array([speaker_fold(s) for s in val.speakers()])
    rows: list[dict[str, Any]] = []
    for fold in (0, 1):
        other = val.subset(folds != fold)
        rows += protocol(
            val.subset(folds == fold),
            other if extra is None else with_negatives(other, extra),
            reps=reps,
            options=options,
            lever=lever,
            encoders=encoders,
            free_clips=free_clips,
        )
    return rows


def _cache_key(tag: str, clips: Sequence[Clip], what: str) -> str:
    digest = hashlib.sha1()
    digest.update(tag.encode())
    digest.update(what.encode())
    for clip in clips:
        digest.update(str(clip.path).encode())
    return digest.hexdigest()[:16]


def model_table(model: Classifier, clips: Sequence[Clip], cache: Path | None) -> tuple[Any, Any]:
    """(scores, embeddings) of each clip as `handd classify` sees it (its loudest second)."""
    path = cache / f"enroll-{_cache_key(model.sha256, clips, 'model')}.npz" if cache else None
    if path is not None and path.is_file():
        with np.load(path) as data:
            return data["scores"], data["embeddings"]
    scores, embeddings = [], []
    for clip in clips:
        prediction = model.classify(wavfile.one_second(wavfile.read(clip.path), model.window_samples))
        assert prediction.embedding is not None
        scores.append([prediction.scores[label] for label in LABELS])
        embeddings.append(prediction.embedding)
    out = np.asarray(scores, np.float32), np.asarray(embeddings, np.float32)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, scores=out[0], embeddings=out[1])
    return out


def ge2e_table(clips: Sequence[Clip], cache: Path | None, model: Classifier) -> npt.NDArray[np.float32]:
    """The converted GE2E encoder's voice vector of each clip's window (the keyword model's window length:
    what the daemon's trigger cuts and hands to the encoder)."""
    from handd.listen.speaker import SpeakerEncoder

    encoder = SpeakerEncoder.load()
    window = model.window_samples
    path = cache / f"enroll-{_cache_key(f'window {window}', clips, encoder.tag)}.npz" if cache else None
    if path is not None and path.is_file():
        with np.load(path) as data:
            return np.asarray(data["voices"], np.float32)
    out = np.asarray(
        [encoder.embed(wavfile.one_second(wavfile.read(clip.path), window)) for clip in clips], np.float32
    )
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, voices=out)
    return out


def build_table(
    model: Classifier,
    clips: Sequence[Clip],
    cache: Path | None,
    encoders: Sequence[str],
    voice_clips: int | None = None,
) -> Table:
    """The table; with ``voice_clips``, speaker-encoder vectors for a seeded subset of that many clips only
    (enough for a bank's threshold, at a fraction of the encoder's time)."""
    scores, embeddings = model_table(model, clips, cache)
    voices: dict[str, npt.NDArray[np.float32]] = {"model": embeddings}
    if "ge2e" in encoders:
        chosen = list(clips)
        if voice_clips is not None and voice_clips < len(chosen):
            order = np.random.default_rng(0).permutation(len(chosen))[:voice_clips]
            chosen = [chosen[i] for i in sorted(order)]
        voices["ge2e"] = ge2e_table(chosen, cache, model)
    return Table(list(clips), scores, embeddings, voices)


def synthetic_clips(synth_dir: Path, words: Sequence[str] | None = None) -> list[Clip]:
    """The cached synthetic clips of unknown words (``<synth_dir>/<engine>/unknown/<word>__<voice>.wav``,
    `handd.learn.synth`'s layout) whose word is one of ``words`` (default: its near-homophones of the
    commands), each voice a speaker of its own: hard negatives for a bank."""
    from handd.learn.synth import NEAR_HOMOPHONES, _safe

    wanted = {_safe(w) for w in (words if words is not None else NEAR_HOMOPHONES)}
    clips = []
    for path in sorted(synth_dir.glob("*/unknown/*.wav")):
        word, _, voice = path.stem.partition("__")
        if word in wanted:
            engine = path.parent.parent.name
            clips.append(Clip(path, "unknown", word, f"synth-{engine}", f"synth-{engine}:{voice}"))
    return clips


def with_negatives(bank: Table, extra: Table) -> Table:
    """The bank with ``extra``'s windows added; its voices stay those of the real speakers (a bank's
    voices may be a subset of its windows: `_bank_without`)."""
    return Table(
        [*bank.clips, *extra.clips],
        np.concatenate([bank.scores, extra.scores]),
        np.concatenate([bank.embeddings, extra.embeddings]),
        dict(bank.voices),
    )


def _synthetic_options(
    options: Mapping[str, Any] | None, synthetic: Table | None
) -> tuple[dict[str, Any], Table | None]:
    """A lever's `enrollment.fit` options and the windows its bank gains (`SYNTHETIC`)."""
    options = dict(options or {})
    where = options.pop(SYNTHETIC, None)
    if where is None or synthetic is None:
        return options, None
    if where == "heads":
        options["hard_negatives"] = Negatives(
            synthetic.embeddings, synthetic.scores, None, synthetic.labels()
        )
        return options, None
    return options, synthetic


def write_bank(model: Classifier, table: Table, out: Path | None = None) -> Path:
    """The calibration bank beside the model (float16: about 2 kB a clip)."""
    path = out or bank_path(model.model_path)
    extra: dict[str, Any] = {}
    if "ge2e" in table.voices:
        from handd.listen.speaker import SpeakerEncoder

        extra["speakers"] = table.voices["ge2e"].astype(np.float16)
        extra["speakers_encoder"] = np.array(SpeakerEncoder.load().tag)
    temp = path.with_name(f".{path.name}.tmp.npz")  # a reader (the daemon, a test) never sees half a bank
    np.savez_compressed(
        temp,
        format=np.array(BANK_FORMAT),
        model_sha256=np.array(model.sha256),
        embeddings=table.embeddings.astype(np.float16),
        scores=table.scores.astype(np.float16),
        labels=table.labels().astype(np.int8),
        clips=np.array(len(table.clips)),
        **extra,
    )
    temp.replace(path)
    return path


def _decide(
    probs: npt.NDArray[Any], threshold: float | npt.NDArray[Any] = THRESHOLD
) -> npt.NDArray[np.int64]:
    """Each window's decision: its top label where that reaches ``threshold`` (one, or one per window)."""
    top = np.argmax(probs, axis=1)
    confident = probs[np.arange(len(top)), top] >= threshold
    return np.where(confident, top, UNKNOWN).astype(np.int64)


def eer(own: npt.NDArray[Any], others: npt.NDArray[Any]) -> float:
    """Equal error rate of a match score: owner windows should score high, others low."""
    if not len(own) or not len(others):
        return float("nan")
    thresholds = np.unique(np.concatenate([own, others]))
    miss = np.array([np.mean(own < t) for t in thresholds])
    false = np.array([np.mean(others >= t) for t in thresholds])
    i = int(np.argmin(np.abs(miss - false)))
    return float((miss[i] + false[i]) / 2)


def protocol(
    test: Table,
    bank: Table,
    ks: Sequence[int] = KS,
    reps: int = 3,
    free_clips: int = 6,
    threshold: float = THRESHOLD,
    options: Mapping[str, Any] | None = None,
    lever: str = SHIPPED,
    encoders: Sequence[str] | None = None,
) -> list[dict[str, Any]]:
    """One row per (speaker, k, rep, voice encoder) with every measured figure. ``options`` go to
    `enrollment.fit` (the levers), but for `BAR` and `BAR_MARGIN` (the other-voice bar, `VOICE_BAR`
    without them); a bank window of the speaker enrolled is never their negative (so the
    validation speakers can be measured against a bank of the others)."""
    labels, speakers = test.labels(), test.speakers()
    rows: list[dict[str, Any]] = []
    commands = [LABELS.index(c) for c in COMMANDS]
    for speaker in sorted(set(speakers)):
        mine = speakers == speaker
        for k in ks:
            words = [w for w in commands if int(np.sum(mine & (labels == w))) >= k + 1]
            if not words:
                continue
            for rep in range(reps):
                rng = np.random.default_rng(1000 * k + rep)
                enrol, held = [], []
                for w in words:
                    idx = np.flatnonzero(mine & (labels == w))
                    rng.shuffle(idx)
                    enrol += list(idx[:k])
                    held += list(idx[k:])
                own_other = np.flatnonzero(mine & (labels == UNKNOWN))
                rng.shuffle(own_other)
                free = own_other[:free_clips]
                for encoder, voices in test.voices.items():
                    if encoders is not None and encoder not in encoders:
                        continue
                    rows.append(
                        _one(
                            test,
                            bank,
                            speaker,
                            k,
                            rep,
                            encoder,
                            voices,
                            words,
                            enrol,
                            held,
                            free,
                            threshold,
                            options or {},
                        )
                        | {"lever": lever}
                    )
    return rows


def _one(
    test: Table,
    bank: Table,
    speaker: str,
    k: int,
    rep: int,
    encoder: str,
    voices: npt.NDArray[np.float32],
    words: list[int],
    enrol: list[int],
    held: list[int],
    free: npt.NDArray[np.int64],
    threshold: float,
    options: Mapping[str, Any],
) -> dict[str, Any]:
    labels, speakers = test.labels(), test.speakers()
    e, p = test.embeddings, test.scores
    fit_options = dict(options)
    bar, bar_margin = fit_options.pop(BAR, VOICE_BAR), float(fit_options.pop(BAR_MARGIN, 0.0))
    takes = {LABELS[w]: [e[i] for i in enrol if labels[i] == w] for w in words}
    take_scores = {LABELS[w]: [p[i] for i in enrol if labels[i] == w] for w in words}
    negatives = _bank_without(bank, encoder, speaker)
    enrollment: Enrollment = fit(
        takes,
        labels=LABELS,
        model_sha256="eval",
        threshold=threshold,
        take_scores=take_scores,
        other_speech=[e[i] for i in free],
        other_scores=[p[i] for i in free],
        bank=negatives,
        voice_windows=[voices[i] for i in [*enrol, *free]],
        voice_encoder=encoder,
        **fit_options,
    )
    held_idx = np.array(held)
    unknown_idx = np.setdiff1d(np.flatnonzero(labels == UNKNOWN), free)
    others = speakers != speaker
    others_cmd = np.flatnonzero(others & (labels != UNKNOWN))
    assert enrollment.voice is not None
    voice = enrollment.voice
    match = np.array([voice.match(v) for v in voices])
    owner_pass = match >= voice.threshold
    need = enrollment.required_confidences(match, threshold, bar, bar_margin)  # the other-voice bar
    before_held = _decide(p[held_idx], threshold) == labels[held_idx]
    after_p = enrollment.adapt_many(p[held_idx], e[held_idx])
    after_held = _decide(after_p, need[held_idx]) == labels[held_idx]
    # owner-only on ignores the other-voice bar (`Decider`): its figures are the threshold's and the voice's
    owner_held = (_decide(after_p, threshold) == labels[held_idx]) & owner_pass[held_idx]
    unk_before = _decide(p[unknown_idx], threshold) != UNKNOWN
    unk_adapted = enrollment.adapt_many(p[unknown_idx], e[unknown_idx])
    unk_after = _decide(unk_adapted, need[unknown_idx]) != UNKNOWN
    unk_own = speakers[unknown_idx] == speaker
    unk_owner_only = (_decide(unk_adapted, threshold) != UNKNOWN) & owner_pass[unknown_idx]
    others_p = enrollment.adapt_many(p[others_cmd], e[others_cmd])
    others_accepted = _decide(others_p, need[others_cmd]) != UNKNOWN
    others_heard = _decide(others_p, threshold) != UNKNOWN  # what owner-only's voice check is given
    mine_rest = np.setdiff1d(np.flatnonzero(~others), [*enrol, *free])
    unenrolled = np.flatnonzero(~others & (labels != UNKNOWN) & ~np.isin(labels, words))
    unenrolled_after = _decide(enrollment.adapt_many(p[unenrolled], e[unenrolled]), need[unenrolled])
    return {
        "speaker": speaker,
        "source": test.clips[held[0]].source,
        "k": k,
        "rep": rep,
        "encoder": encoder,
        "words": [LABELS[w] for w in words],
        "held": len(held),
        "recall_before": float(before_held.mean()),
        "recall_after": float(after_held.mean()),
        "recall_owner_only": float(owner_held.mean()),
        "unknown_before": float(unk_before.mean()),
        "unknown_after": float(unk_after.mean()),
        "unknown_owner_only": float(unk_owner_only.mean()),
        "unknown_own_after": float(unk_after[unk_own].mean()) if unk_own.any() else None,
        "unknown_others_after": float(unk_after[~unk_own].mean()) if (~unk_own).any() else None,
        "others_commands": len(others_cmd),
        "others_accepted": float(others_accepted.mean()),
        "others_accepted_owner_only": float((others_heard & owner_pass[others_cmd]).mean()),
        "others_rejected_by_voice": float(1.0 - owner_pass[others_cmd][others_heard].mean())
        if others_heard.any()
        else float("nan"),
        "voice_eer": eer(match[mine_rest], match[others]),
        "unenrolled": len(unenrolled),  # the owner's commands of words too few takes to enrol
        "unenrolled_before": float(np.mean(_decide(p[unenrolled], threshold) == labels[unenrolled]))
        if len(unenrolled)
        else None,
        "unenrolled_after": float(np.mean(unenrolled_after == labels[unenrolled]))
        if len(unenrolled)
        else None,
        "voice_threshold": voice.threshold,
        "fit_s": enrollment.info.get("fit_s", 0.0),
    }


def _bank_without(bank: Table, encoder: str, speaker: str) -> Negatives:
    """The bank as calibration negatives, without the windows of ``speaker`` (if the bank holds any)."""
    keep = bank.speakers() != speaker
    voices = bank.voices.get(encoder)
    if voices is not None and len(voices) == len(bank.clips):
        voices = voices[keep]
    elif voices is not None and not keep.all():
        voices = None  # a subset's voices cannot be matched to the speaker's rows: leave them out
    return Negatives(bank.embeddings[keep], bank.scores[keep], voices, bank.labels()[keep])


def summarize(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per (k, encoder): take-weighted recalls, mean rates, speakers better / not worse."""
    groups: dict[tuple[int, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        lever = row.get("lever", SHIPPED)
        groups[(row["k"], row["encoder"] + ("" if lever == SHIPPED else f" {lever}"))].append(row)
    out: dict[str, Any] = {}
    for (k, encoder), members in sorted(groups.items()):
        weights = np.array([m["held"] for m in members], float)

        def weighted(key: str, members: list[dict[str, Any]] = members, weights: Any = weights) -> float:
            return float(np.average([m[key] for m in members], weights=weights))

        def mean(key: str, members: list[dict[str, Any]] = members) -> float:
            values = [m[key] for m in members if m.get(key) is not None and m[key] == m[key]]
            return float(np.mean(values)) if values else float("nan")

        per_speaker: dict[str, list[tuple[float, float]]] = defaultdict(list)
        for m in members:
            per_speaker[m["speaker"]].append((m["recall_before"], m["recall_after"]))
        means = {s: np.mean(v, axis=0) for s, v in per_speaker.items()}
        improvable = [s for s, (b, _a) in means.items() if b < 1.0]
        out[f"k={k} {encoder}"] = {
            "speakers": len(per_speaker),
            "held_takes": int(weights.sum() / max(1, len({m["rep"] for m in members}))),
            "recall_before": weighted("recall_before"),
            "recall_after": weighted("recall_after"),
            "recall_owner_only": weighted("recall_owner_only"),
            "speaker_recall_before": float(np.mean([m[0] for m in means.values()])),
            "speaker_recall_after": float(np.mean([m[1] for m in means.values()])),
            "unknown_before": mean("unknown_before"),
            "unknown_after": mean("unknown_after"),
            "unknown_owner_only": mean("unknown_owner_only"),
            "unknown_own_after": mean("unknown_own_after"),
            "unknown_others_after": mean("unknown_others_after"),
            "others_accepted": mean("others_accepted"),
            "others_accepted_owner_only": mean("others_accepted_owner_only"),
            "others_rejected_by_voice": mean("others_rejected_by_voice"),
            "voice_eer": mean("voice_eer"),
            "speakers_better": sum(1 for s in improvable if means[s][1] > means[s][0]),
            "speakers_improvable": len(improvable),
            "speakers_worse": sum(1 for s, (b, a) in means.items() if a < b),
            "fit_s": mean("fit_s"),
            "unenrolled_before": mean("unenrolled_before"),
            "unenrolled_after": mean("unenrolled_after"),
        }
    return out


def _pct(x: float) -> str:
    return "-" if x != x else f"{100 * x:.1f} %"


def markdown(summary: dict[str, Any], qualifying: dict[int, int], title: str) -> str:
    lines = [f"# Enrollment evaluation: {title}", ""]
    lines.append(
        "Qualifying test speakers per k: " + ", ".join(f"k={k}: {n}" for k, n in sorted(qualifying.items()))
    )
    lines += [
        "",
        "Owner recall is over held-out takes (the speaker with most takes weighs most); per speaker: the "
        "mean of the speakers' own recalls.",
        "",
        "| k, voice encoder | speakers | owner recall before | after | owner-only | per speaker before "
        "| after | unknown accepted "
        "before | after | owner-only | others' commands accepted | with owner-only | rejected by voice | "
        "voice EER | better / improvable (worse) | own unenrolled commands before | after |",
        "|---" * 18 + "|",
    ]
    for key, s in summary.items():
        cells = [
            key,
            str(s["speakers"]),
            _pct(s["recall_before"]),
            _pct(s["recall_after"]),
            _pct(s["recall_owner_only"]),
            _pct(s["speaker_recall_before"]),
            _pct(s["speaker_recall_after"]),
            _pct(s["unknown_before"]),
            _pct(s["unknown_after"]),
            _pct(s["unknown_owner_only"]),
            _pct(s["others_accepted"]),
            _pct(s["others_accepted_owner_only"]),
            _pct(s["others_rejected_by_voice"]),
            _pct(s["voice_eer"]),
            f"{s['speakers_better']} / {s['speakers_improvable']} ({s['speakers_worse']})",
            _pct(s.get("unenrolled_before", float("nan"))),
            _pct(s.get("unenrolled_after", float("nan"))),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plots(rows: list[dict[str, Any]], test: Table, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    rows = [r for r in rows if r.get("lever", SHIPPED) == SHIPPED]
    first = next(iter(test.voices))
    model_rows = [r for r in rows if r["encoder"] == first]
    for k, marker in zip(KS, "o^sDv", strict=True):
        per: dict[str, list[tuple[float, float]]] = defaultdict(list)
        for r in model_rows:
            if r["k"] == k:
                per[r["speaker"]].append((r["recall_before"], r["recall_after"]))
        if per:
            points = np.array([np.mean(v, axis=0) for v in per.values()])
            axes[0].scatter(points[:, 0], points[:, 1], marker=marker, label=f"k={k}", alpha=0.7)
    axes[0].plot([0, 1], [0, 1], color="grey", lw=0.8)
    axes[0].set(xlabel="owner recall, general model", ylabel="owner recall, enrolled", title="per speaker")
    axes[0].legend()
    summary = summarize(rows)
    ks = sorted({r["k"] for r in model_rows})
    before = [summary[f"k={k} {first}"]["recall_before"] for k in ks]
    after = [summary[f"k={k} {first}"]["recall_after"] for k in ks]
    unk_b = [summary[f"k={k} {first}"]["unknown_before"] for k in ks]
    unk_a = [summary[f"k={k} {first}"]["unknown_after"] for k in ks]
    axes[1].plot(ks, before, "o--", label="recall, general")
    axes[1].plot(ks, after, "o-", label="recall, enrolled")
    twin = axes[1].twinx()
    twin.plot(ks, unk_b, "x--", color="red", label="unknown accepted, general")
    twin.plot(ks, unk_a, "x-", color="darkred", label="unknown accepted, enrolled")
    twin.set_ylabel("unknown accepted")
    axes[1].set(xlabel="takes per word (k)", ylabel="owner recall", title="all qualifying test speakers")
    axes[1].legend(loc="lower left", fontsize=8)
    twin.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path = out / "enroll_recall.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)

    fig, ax = plt.subplots(figsize=(6, 4.2))
    for encoder in test.voices:
        values = [
            r["voice_eer"] for r in rows if r["encoder"] == encoder and r["voice_eer"] == r["voice_eer"]
        ]
        ax.hist(values, bins=20, range=(0, 0.6), alpha=0.6, label=f"{encoder} (mean {np.mean(values):.1%})")
    ax.set(xlabel="voice-match equal error rate per enrollment", ylabel="enrollments", title="owner-only")
    ax.legend()
    fig.tight_layout()
    path = out / "enroll_voice_eer.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    written.append(path)
    return written


def main(
    folder: Path,
    model_path: Path | None,
    out: Path,
    encoders: Sequence[str] = ("model",),
    reps: int = 3,
    cache: Path | None = Path("cache"),
    bank_out: Path | None = None,
    bank_voices: int = 300,
    levers: Sequence[str] = (),
    split: str = "test",
    free_clips: int = 6,
) -> int:
    try:
        model = Classifier.load(model_path or DEFAULT_MODEL, embedding=True)
        data = load_folder(folder)
    except HanddError as error:
        print(f"handd eval enroll: {error}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    synthetic = None
    if any(LEVERS[lever].get(SYNTHETIC) for lever in (SHIPPED, *levers)):
        synth_dir = (cache or Path("cache")) / "synth"
        clips = synthetic_clips(synth_dir)
        if not clips:
            print(f"handd eval enroll: no synthetic near-words under {synth_dir}", file=sys.stderr)
            return 2
        synthetic = build_table(model, clips, cache, ())
    if split == "val":  # choosing levers: halves of the validation speakers against each other
        test = build_table(model, data.select("val"), cache, encoders)

        def run(options: Mapping[str, Any] | None, lever: str, voice: Sequence[str] | None) -> Any:
            options, extra = _synthetic_options(options, synthetic)
            return validation_folds(test, reps, options, lever, voice, free_clips, extra)
    else:
        test = build_table(model, data.select("test"), cache, encoders)
        bank = build_table(model, data.select("val"), cache, encoders, voice_clips=bank_voices)
        if bank_out is not None:
            print(f"bank: {write_bank(model, bank, bank_out)}", file=sys.stderr)

        def run(options: Mapping[str, Any] | None, lever: str, voice: Sequence[str] | None) -> Any:
            options, extra = _synthetic_options(options, synthetic)
            return protocol(
                test,
                bank if extra is None else with_negatives(bank, extra),
                reps=reps,
                options=options,
                lever=lever,
                encoders=voice,
                free_clips=free_clips,
            )

    rows = run(None, SHIPPED, None)
    for lever in dict.fromkeys(levers):  # the other levers, with the daemon's voice encoder only
        if lever != SHIPPED:
            rows += run(LEVERS[lever], lever, ["ge2e" if "ge2e" in test.voices else "model"])
    labels, speakers = test.labels(), test.speakers()
    qualifying = {
        k: sum(
            1
            for s in set(speakers)
            if any(int(np.sum((speakers == s) & (labels == LABELS.index(c)))) >= k + 1 for c in COMMANDS)
        )
        for k in KS
    }
    summary = summarize(rows)
    (out / "enroll_rows.json").write_text(json.dumps(rows, indent=1))
    (out / "enroll_summary.json").write_text(json.dumps({"qualifying": qualifying, **summary}, indent=1))
    title = f"{model.model_path.name}, {'validation' if split == 'val' else 'test'} speakers"
    (out / "ENROLL.md").write_text(markdown(summary, qualifying, title))
    plots(rows, test, out)
    print(markdown(summary, qualifying, model.model_path.name))
    return 0
