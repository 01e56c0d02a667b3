"""The experiment's steps as a graph: each step names the steps whose results it uses. `--redo`
follows it forwards (a step and everything built on it), `--only` backwards (a step and
everything it needs)."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping


class StepError(ValueError):
    """A step name the experiment does not have."""


def built_on(asked: list[str], needs: Mapping[str, tuple[str, ...]]) -> list[str]:
    """`asked` and every step that needs one of them, directly or through others, in the order of
    `needs` (the run's order)."""
    _check(asked, needs, "to redo")
    return _closure(asked, needs, lambda step: (later for later, required in needs.items() if step in required))


def needed_for(asked: list[str], needs: Mapping[str, tuple[str, ...]]) -> list[str]:
    """`asked` and every step they need, directly or through others, in the order of `needs`."""
    _check(asked, needs, "to run")
    return _closure(asked, needs, lambda step: needs[step])


def _closure(
    asked: list[str], needs: Mapping[str, tuple[str, ...]], neighbours: Callable[[str], Iterable[str]]
) -> list[str]:
    reached, frontier = set(asked), list(asked)
    while frontier:
        for step in neighbours(frontier.pop()):
            if step not in reached:
                reached.add(step)
                frontier.append(step)
    return [step for step in needs if step in reached]


def _check(asked: list[str], needs: Mapping[str, tuple[str, ...]], purpose: str) -> None:
    unknown = [step for step in asked if step not in needs]
    if unknown:
        raise StepError(f"no step {unknown[0]!r} {purpose}; the steps are: {', '.join(map(repr, needs))}")
