"""Does the action read the instruction where nothing else can tell? (teacher-forced, held out)

A path and its sibling (`adageovln world siblings`; the sibling's trajectory id is the source's
plus `SIBLING_ID_OFFSET`) start from the same pose and go to goals in different rooms. Their oracle
trajectories show the same frames with the same labels up to the first step p where the labels
part; at p both trajectories have shown the same frames and the same earlier answers, and only
the instruction differs. So at p a policy that ignores its instruction gives the same action
distribution for both trajectories, and it can be right on at most one of the two: its **pair accuracy** (both labels the argmax under their own instruction)
is exactly 0, whatever it learned from the frames.

Scored on the source trajectory's own sample (its frames, GFM features and answers up to p, which
equal the sibling's), once with each of the two trajectories' instructions of the same rank (the
r-th instruction of each, for every rank both have). With a = the source's label at p, b = the
sibling's, p_s / p_b the action distributions under the source's / the sibling's instruction:

- `pair_accuracy`: argmax p_s = a and argmax p_b = b (0 for a policy blind to the words);
- `accuracy`: the mean of those two hits (at most 0.5 when blind);
- `log_ratio`: ½[(log p_s(a) − log p_b(a)) + (log p_b(b) − log p_s(b))] in nats, averaged: how far
  the words pull each label towards their own trajectory (0 when blind);
- `l1`: the mean L1 distance between p_s and p_b (0 when blind, 2 when disjoint).

`by_parting` gives the same scores for the pairs that part at step 0 (the instruction's first
phrase decides), later in the first window of a dialogue policy, and in a later window (the words
must reach the decision through the window's prefix again, after the memory frames).

Those frames are also where training can teach the words: everywhere else the frames predict the
labels. `mark_partings` (`adageovln mark-partings`) writes new roots whose pair trajectories carry
`frame_weights` (SFT's per-frame loss multiplier) of `weight` at the parting frame and the
`span` − 1 frames after it, in both trajectories of each pair, and 1 elsewhere.
"""

from __future__ import annotations

from pathlib import Path

import torch

from adageovln.data.annotations import write_linked_root
from adageovln.data.trajectories import Trajectories
from adageovln.envs.world.sibling_ids import parting_step, sibling_key
from adageovln.errors import DatasetError
from adageovln.training.feature_cache import FeatureCache
from adageovln.training.frame_weights import checked_marking, scale_frames
from adageovln.training.sft import LogitsCapture, evenly_spaced_indices, turn_action_scores
from adageovln.training.step_samples import StepSamples


def sibling_pairs(sources: Trajectories, siblings: Trajectories) -> list[tuple[int, int, int]]:
    """`(source entry index, sibling entry index, parting step)` for every trajectory of `sources`
    whose sibling (`sibling_key`) is in `siblings` and whose labels part from it."""
    by_id = {e.id: k for k, e in enumerate(siblings.entries)}
    pairs = []
    for j, source in enumerate(sources.entries):
        k = by_id.get(sibling_key(source.id))
        if k is None:
            continue
        step = parting_step(source.step_labels(), siblings.entry(k).step_labels())
        if step is not None:
            pairs.append((j, k, step))
    return pairs


PARTING_BUCKETS = ("step_0", "first_window", "later_windows")


def parting_bucket(step: int, window_turns: int) -> str:
    """Which of `PARTING_BUCKETS` a pair parting at `step` falls in (`window_turns`: the policy's
    turns per dialogue window, 1 for a per-step policy)."""
    if step == 0:
        return "step_0"
    return "first_window" if step < window_turns else "later_windows"


def sibling_pair_scores(policy, data: str | Path, siblings: str | Path, cache: str | Path | None = None,
                        max_pairs: int = 256) -> dict:
    """The module doc's scores over at most `max_pairs` pairs (spread evenly over the pairs found):
    `data` holds the source trajectories (with `cache`, their GFM features), `siblings` the
    siblings' trajectories (labels and instructions only: no features are read). Returns `pairs`,
    `pair_metrics`' scores over all, and `by_parting`: {bucket: `pairs` and those scores} for each
    non-empty `parting_bucket`."""
    sources, sibling_root, pairs = _spread_pairs(data, siblings, max_pairs)
    samples = StepSamples(sources, policy, FeatureCache(cache) if cache else None)
    dialogue = policy.processor.config.prompt_mode == "dialogue"
    width = policy.processor.config.window_turns if dialogue else 1
    index_of = {key: i for i, key in enumerate(samples.index)}
    first_tokens = torch.tensor([p[0] for p in policy.processor.action_pieces(0)])
    capture = LogitsCapture(policy.vlm.lm_head)
    was_training = policy.training
    policy.eval()
    own, other, labels, buckets = [], [], [], []
    try:
        with torch.no_grad():
            for j, k, step in pairs:
                start = step - step % width
                index = index_of[(j, start)]
                example = samples.example(index, index)
                source_label = sources.entry(j).step_labels()[step]
                sibling_label = sibling_root.entry(k).step_labels()[step]
                texts = zip(sources.entry(j).instructions, sibling_root.entry(k).instructions)
                for source_text, sibling_text in texts:
                    rows = []
                    for text in (source_text, sibling_text):
                        batch = policy.make_batch([{**example, "instruction": text}])
                        policy(batch)
                        rows.append(turn_action_scores(capture.logits, batch["answer_turns"], first_tokens)[step - start])
                    own.append(rows[0])
                    other.append(rows[1])
                    labels.append((source_label, sibling_label))
                    buckets.append(parting_bucket(step, width))
    finally:
        capture.close()
        policy.train(was_training)
    own_scores, other_scores, label_pairs = torch.stack(own), torch.stack(other), torch.tensor(labels)
    by_parting = {}
    for bucket in PARTING_BUCKETS:
        rows = torch.tensor([b == bucket for b in buckets])
        if rows.any():
            count = sum(parting_bucket(step, width) == bucket for _, _, step in pairs)
            by_parting[bucket] = {"pairs": float(count),
                                  **pair_metrics(own_scores[rows], other_scores[rows], label_pairs[rows])}
    return {"pairs": float(len(pairs)), **pair_metrics(own_scores, other_scores, label_pairs), "by_parting": by_parting}


def _spread_pairs(data: str | Path, siblings: str | Path, max_pairs: int):
    """(sources, siblings, at most `max_pairs` of their `sibling_pairs` spread evenly); a DatasetError
    when the two roots hold no pair."""
    sources, sibling_root = Trajectories(data), Trajectories(siblings)
    pairs = sibling_pairs(sources, sibling_root)
    if not pairs:
        raise DatasetError(f"{siblings}: no trajectory is the sibling of one in {data} with labels that part from it; "
                           "collect the siblings of the same split (world siblings, then collect-trajectories)")
    return sources, sibling_root, [pairs[i] for i in evenly_spaced_indices(len(pairs), max_pairs)]


def match_pair_scores(policy, data: str | Path, siblings: str | Path, cache: str | Path | None = None,
                      delay: int = 4, max_pairs: int = 256) -> dict:
    """The instruction-match head on held-out pairs (`adageovln.training.instruction_match`): every
    window of a source trajectory holding a turn at frame >= p + `delay` (p: the parting) is scored
    under the source's instruction and under its sibling's (first of each), at those turns. Returns
    `pairs`, `turns`, `own_accuracy` (argmax own under the own words), `other_accuracy` (argmax
    other under the sibling's), `pair_accuracy` (the own words' own-logit margin above the
    sibling words', ties counting half: 0.5 for a head blind to the words), `ce` (nats; ln 2 ≈ 0.693 at chance), and
    the same by `first_window` / `later_windows` of the scored turn."""
    if policy.match_head is None:
        raise ValueError("this policy has no instruction-match head; train it with --match-weight > 0")
    sources, sibling_root, pairs = _spread_pairs(data, siblings, max_pairs)
    samples = StepSamples(sources, policy, FeatureCache(cache) if cache else None)
    width = policy.processor.config.window_turns if policy.processor.config.prompt_mode == "dialogue" else 1
    capture = LogitsCapture(policy.match_head)
    was_training = policy.training
    policy.eval()
    partner = {j: (k, step) for j, k, step in pairs}
    margins, later = [], []  # per scored turn: (own-words margin, sibling-words margin); in a later window
    try:
        with torch.no_grad():
            for index, (j, start) in enumerate(samples.index):
                if j not in partner:
                    continue
                k, step = partner[j]
                _, frames = samples.turn_frames(index)
                scored = [f >= step + delay for f in frames]
                if not any(scored):
                    continue
                example = samples.example(index, index)
                rows = []
                for text in (sources.entry(j).instructions[0], sibling_root.entry(k).instructions[0]):
                    policy(policy.make_batch([{**example, "instruction": text, "match": [-100] * len(frames)}]))
                    logits = capture.logits.float()
                    rows.append((logits[:, 1] - logits[:, 0])[torch.tensor(scored)])
                margins.append(torch.stack(rows, dim=1))
                later.extend([start >= width] * int(sum(scored)))
    finally:
        capture.close()
        policy.train(was_training)
    if not margins:
        raise DatasetError(f"no window of {data} reaches {delay} frames past its parting; lower the delay")
    all_margins, in_later = torch.cat(margins).double(), torch.tensor(later)
    out = {"pairs": float(len(pairs)), **_match_metrics(all_margins)}
    for name, rows in (("first_window", ~in_later), ("later_windows", in_later)):
        if rows.any():
            out[name] = _match_metrics(all_margins[rows])
    return out


def _match_metrics(margins: torch.Tensor) -> dict[str, float]:
    """Scores of `margins [N, 2]` (logit own − logit other under the own / the sibling's words)."""
    own, other = margins[:, 0], margins[:, 1]
    ce = 0.5 * (torch.nn.functional.softplus(-own) + torch.nn.functional.softplus(other))
    return {"turns": float(len(margins)), "own_accuracy": float((own > 0).double().mean()),
            "other_accuracy": float((other < 0).double().mean()),
            "pair_accuracy": float(((own > other).double() + 0.5 * (own == other).double()).mean()),
            "ce": float(ce.mean())}


def pair_metrics(source_scores: torch.Tensor, sibling_scores: torch.Tensor, labels: torch.Tensor) -> dict[str, float]:
    """`source_scores` / `sibling_scores` `[N, 4]`: action scores of the same input under the
    source's / the sibling's instruction; `labels [N, 2]`: (source label, sibling label), never
    equal. Returns `samples`, `pair_accuracy`, `accuracy`, `log_ratio`, `l1` (module doc)."""
    if labels.shape[0] == 0 or bool((labels[:, 0] == labels[:, 1]).any()):
        raise ValueError("pair_metrics needs at least one sample and two different labels per sample")
    log_s, log_b = source_scores.double().log_softmax(dim=1), sibling_scores.double().log_softmax(dim=1)
    a, b = labels[:, :1], labels[:, 1:]
    hit_s = source_scores.argmax(dim=1) == labels[:, 0]
    hit_b = sibling_scores.argmax(dim=1) == labels[:, 1]
    ratio = 0.5 * ((log_s.gather(1, a) - log_b.gather(1, a)) + (log_b.gather(1, b) - log_s.gather(1, b)))
    return {
        "samples": float(labels.shape[0]),
        "pair_accuracy": float((hit_s & hit_b).double().mean()),
        "accuracy": float(0.5 * (hit_s.double().mean() + hit_b.double().mean())),
        "log_ratio": float(ratio.mean()),
        "l1": float((log_s.exp() - log_b.exp()).abs().sum(dim=1).mean()),
    }


def mark_partings(sources: list[str | Path], siblings: str | Path, out: str | Path, weight: float,
                  span: int = 1) -> dict[str, int]:
    """Write `out/{name}` for each root of `sources` and for `siblings` (names: the roots' folder
    names, which must differ): the same trajectories and frames (linked), with `frame_weights`
    multiplied by `weight` at frames p .. p + span − 1 of both trajectories of every pair that
    parts at p (module doc). Returns `pairs` and `frames` (weighted frames, both sides)."""
    roots = checked_marking("mark_partings", [*sources, siblings], out, weight, span)
    out = Path(out)
    loaded = [Trajectories(root) for root in roots]  # the sources', then the siblings'
    marks: list[dict[int, int]] = [{} for _ in roots]  # per root: entry index -> parting step
    for r, source in enumerate(loaded[:-1]):
        for j, k, step in sibling_pairs(source, loaded[-1]):
            marks[r][j] = step
            marks[-1][k] = step
    if not marks[-1]:
        raise DatasetError(f"{siblings}: no trajectory is the sibling of one in {[str(s) for s in sources]} with labels "
                           "that part from it; collect the siblings of the same paths")
    frames = 0
    for root, trajectories, marked in zip(roots, loaded, marks, strict=True):
        entries = []
        for j, entry in enumerate(trajectories.entries):
            if j in marked:
                chosen = range(marked[j], min(marked[j] + span, entry.num_frames))
                entry = scale_frames(entry, list(chosen), weight)
                frames += len(chosen)
            entries.append(entry)
        write_linked_root(root, out / root.name, entries)
    return {"pairs": len(marks[-1]), "frames": frames}
