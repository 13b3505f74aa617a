"""Instruction segmentation into navigation subgoals (paper §III-C, instruction-conditioned relevance).

`split_instruction(text)` cuts an instruction at
1. punctuation: `. , ; : ! ?` and line breaks (a point or comma between digits, as in "2.5 m", is
   not a cut);
2. sequencing markers: "then", "next", "after that", "afterwards", "after which", "once",
   "finally", "lastly", "now" (sentence-initial), "and then" — except "next" in "next to" and after a
   determiner ("the next room", "your next left"), which stay inside their phrase;
3. a conjunction ("and", "but", "or") directly followed by a navigation verb, optionally after one
   adverb ("and turn left", "and slowly walk"), but not one followed by anything else ("the table
   and chairs").
Markers and the conjunctions at a cut belong to no segment; segments keep the instruction's own
words and case, trimmed, and empty segments are dropped. An empty or blank instruction gives [].
"""

from __future__ import annotations

import re

_TOKEN = re.compile(r"\d+(?:[.,]\d+)+|[A-Za-z][A-Za-z'’-]*|\d+|[.,;:!?]|\n|[^\sA-Za-z\d]")
_PUNCT_CUTS = {".", ",", ";", ":", "!", "?", "\n"}
_DETERMINERS = {"the", "a", "an", "your", "this", "that", "its", "their", "our", "my"}
_MARKERS = {"then", "next", "afterwards", "afterward", "once", "finally", "lastly", "subsequently"}
_TWO_WORD_MARKERS = {("after", "that"), ("after", "which"), ("and", "then"), ("and", "next"), ("and", "finally")}
_SENTENCE_START_MARKERS = {"now"}
_CONJUNCTIONS = {"and", "but", "or"}
_ADVERBS = {"slowly", "slightly", "immediately", "carefully", "quickly", "just", "then", "again", "also", "now"}
NAVIGATION_VERBS = frozenset({
    "walk", "walks", "go", "goes", "head", "turn", "turns", "exit", "enter", "take", "continue", "stop",
    "wait", "climb", "move", "proceed", "pass", "make", "veer", "follow", "cross", "stand", "face", "keep",
    "step", "leave", "descend", "ascend", "stay", "navigate", "approach", "reach", "pause", "travel",
    "circle", "curve", "bear", "rotate", "swing", "round", "hang", "come", "get", "look", "find", "halt",
    "advance", "back", "straighten", "begin", "start", "finish", "end", "wind",
})


def split_instruction(text: str) -> list[str]:
    """Split a navigation instruction into subgoal segments (see the module doc for the rules).

    `text`: any string; returns the segments in order, each a substring of `text` (trimmed).
    """
    if not isinstance(text, str):
        raise TypeError(f"split_instruction: text must be a str, got {type(text).__name__}")
    tokens = [(m.group(0), m.start(), m.end()) for m in _TOKEN.finditer(text)]
    words = [t[0].lower() for t in tokens]
    segments: list[str] = []
    start: int | None = None  # index of the first token of the open segment
    i = 0

    def close(end_token: int) -> None:
        nonlocal start
        if start is not None and end_token > start:
            piece = text[tokens[start][1] : tokens[end_token - 1][2]].strip()
            if piece:
                segments.append(piece)
        start = None

    while i < len(tokens):
        cut = _cut_length(words, i, at_sentence_start=start is None)
        if cut:
            close(i)
            i += cut
            continue
        if start is None:
            start = i
        i += 1
    close(len(tokens))
    return segments


def _cut_length(words: list[str], i: int, at_sentence_start: bool) -> int:
    """Number of tokens from `i` that form a cut (0 when token `i` is not a cut)."""
    w = words[i]
    nxt = words[i + 1] if i + 1 < len(words) else ""
    if w in _PUNCT_CUTS:
        return 1
    if (w, nxt) in _TWO_WORD_MARKERS:
        return 2
    if w == "next":
        prev = words[i - 1] if i > 0 else ""
        return 0 if nxt == "to" or prev in _DETERMINERS else 1
    if w in _MARKERS:
        return 1
    if w in _SENTENCE_START_MARKERS and at_sentence_start:
        return 1
    if w in _CONJUNCTIONS:
        if nxt in NAVIGATION_VERBS:
            return 1
        after = words[i + 2] if i + 2 < len(words) else ""
        if nxt in _ADVERBS and after in NAVIGATION_VERBS:
            return 1
    return 0
