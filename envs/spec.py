"""Static description of a task of the suite: variations, language template, expected horizon.

Mirrors the paper's task table (Appendix, "Language-conditioned tasks in RLBench"): every task
has a *variation type* (placement, color, size, category), a number of variations and a
language template whose blanks the variation fills in. Variations are deterministic functions
of the variation index; the colour set is the paper's twenty colours, in the paper's order.

Nothing here imports SAPIEN or ManiSkill, so the suite can be described (CLI listings, configs,
replay buffers) without a simulator.
"""
from __future__ import annotations

import re
import string
from dataclasses import dataclass

#: The paper's 20 colours (name -> RGB in [0, 1]), in the paper's order.
COLORS: dict[str, tuple[float, float, float]] = {
    "red": (1.0, 0.0, 0.0),
    "maroon": (0.5, 0.0, 0.0),
    "lime": (0.0, 1.0, 0.0),
    "green": (0.0, 0.5, 0.0),
    "blue": (0.0, 0.0, 1.0),
    "navy": (0.0, 0.0, 0.5),
    "yellow": (1.0, 1.0, 0.0),
    "cyan": (0.0, 1.0, 1.0),
    "magenta": (1.0, 0.0, 1.0),
    "silver": (0.75, 0.75, 0.75),
    "gray": (0.5, 0.5, 0.5),
    "orange": (1.0, 0.5, 0.0),
    "olive": (0.5, 0.5, 0.0),
    "purple": (0.5, 0.0, 0.5),
    "teal": (0.0, 0.5, 0.5),
    "azure": (0.0, 0.5, 1.0),
    "violet": (0.5, 0.0, 1.0),
    "rose": (1.0, 0.0, 0.5),
    "black": (0.0, 0.0, 0.0),
    "white": (1.0, 1.0, 1.0),
}
COLOR_NAMES: tuple[str, ...] = tuple(COLORS)

#: The paper's size set.
SIZES: tuple[str, ...] = ("short", "tall")

VARIATION_TYPES: tuple[str, ...] = ("placement", "color", "size", "category")

_ENV_ID = re.compile(r"^DNAct-[A-Z][A-Za-z0-9]*-v\d+$")


def color_rgba(name: str, alpha: float = 1.0) -> list[float]:
    """RGBA in [0, 1] of a colour of the paper's set; unknown name -> ``KeyError`` listing the set."""
    if name not in COLORS:
        raise KeyError(f"unknown colour {name!r}; known colours: {', '.join(COLOR_NAMES)}")
    return [*COLORS[name], float(alpha)]


def distinct_colors(target: str, count: int, offset: int = 0) -> list[str]:
    """``count`` colours different from ``target``, taken round-robin from the colour set.

    ``offset`` rotates where the round-robin starts (e.g. a per-episode random integer) so that
    distractors vary between episodes while staying a deterministic function of their inputs.
    """
    if count > len(COLOR_NAMES) - 1:
        raise ValueError(f"at most {len(COLOR_NAMES) - 1} colours differ from {target!r}, asked for {count}")
    others = [c for c in COLOR_NAMES if c != target]
    start = offset % len(others)
    return [others[(start + i) % len(others)] for i in range(count)]


def template_fields(template: str) -> tuple[str, ...]:
    """Names of the ``{field}`` blanks of a language template, in order of appearance."""
    return tuple(f for _, f, _, _ in string.Formatter().parse(template) if f)


@dataclass(frozen=True)
class TaskSpec:
    """What a task is, independently of its simulation.

    env_id: ManiSkill registration id, ``"DNAct-<Name>-v<k>"``.
    name: short snake-case name (``"slide_block"``), as in the paper's table.
    variation_type: one of ``VARIATION_TYPES``.
    num_variations: number of variations (variation indices are ``0 .. num_variations-1``).
    language_template: ``str.format`` template; the task's ``variation_words(v)`` fills it.
    description: one sentence for listings.
    expected_keyframes: number of keyframes of the scripted expert (paper: "Avg. Keyframes").
    generalization_of: env id of the training task this one generalises (unseen objects,
        colours, ...), or ``None`` for a training-suite task.
    """

    env_id: str
    name: str
    variation_type: str
    num_variations: int
    language_template: str
    description: str
    expected_keyframes: int
    generalization_of: str | None = None

    def __post_init__(self) -> None:
        if not _ENV_ID.match(self.env_id):
            raise ValueError(f"TaskSpec.env_id must look like 'DNAct-<Name>-v0', got {self.env_id!r}")
        if self.variation_type not in VARIATION_TYPES:
            raise ValueError(f"TaskSpec.variation_type must be one of {VARIATION_TYPES}, got {self.variation_type!r}")
        if not isinstance(self.num_variations, int) or self.num_variations < 1:
            raise ValueError(f"TaskSpec.num_variations must be a positive int, got {self.num_variations!r}")
        if not isinstance(self.expected_keyframes, int) or self.expected_keyframes < 1:
            raise ValueError(f"TaskSpec.expected_keyframes must be a positive int, got {self.expected_keyframes!r}")
        if not self.language_template.strip():
            raise ValueError("TaskSpec.language_template must not be empty")
        if self.generalization_of is not None and not _ENV_ID.match(self.generalization_of):
            raise ValueError(f"TaskSpec.generalization_of must be an env id or None, got {self.generalization_of!r}")

    @property
    def fields(self) -> tuple[str, ...]:
        """The blanks of the language template."""
        return template_fields(self.language_template)

    def check_variation(self, variation: int) -> int:
        """Return ``variation`` as an int, or raise ``ValueError`` naming the valid range."""
        if isinstance(variation, bool) or not isinstance(variation, (int,)) and not hasattr(variation, "__index__"):
            raise ValueError(f"{self.env_id}: variation must be an int in [0, {self.num_variations - 1}], got {variation!r}")
        v = int(variation)
        if not 0 <= v < self.num_variations:
            raise ValueError(
                f"{self.env_id}: unknown variation {v}; this task has {self.num_variations} "
                f"variation(s): 0..{self.num_variations - 1}"
            )
        return v

    def instruction(self, words: dict[str, str]) -> str:
        """Fill the language template; a missing or extra word is an error naming the blanks."""
        fields = set(self.fields)
        if set(words) != fields:
            raise ValueError(f"{self.env_id}: template {self.language_template!r} needs words {sorted(fields)}, got {sorted(words)}")
        return self.language_template.format(**words)
