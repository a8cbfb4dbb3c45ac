"""The session checklist: which steps of a session are done, from Session.info() (no Qt)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Step:
    """One checklist line."""

    name: str
    done: bool
    detail: str


def session_steps(info: dict) -> list[Step]:
    """Range scan, plan, captures and estimates, each done or not, with a one-line detail."""
    planned, captured = info["planned"], set(info["captured"])
    wanted = planned + [p for p in info.get("held_out", []) if p not in planned]
    got = [p for p in wanted if p in captured]
    results = info["results"]
    size = "x".join(map(str, info["size"]))
    return [
        Step("range scan", info["range"], f"range.exr ({size})" if info["range"] else "not scanned yet"),
        Step("plan", bool(planned), f"{len(planned)} lamps: {', '.join(map(str, planned))}" if planned
             else "no lamps planned yet"),
        Step("captures", bool(wanted) and len(got) == len(wanted),
             f"{len(got)} of {len(wanted)} captured" if wanted else "plan first"),
        Step("estimates", bool(results), ", ".join(results) if results else "no method run yet"),
    ]


def next_step(steps: list[Step]) -> str:
    """What the operator does next, in a few words."""
    todo = next((s for s in steps if not s.done), None)
    if todo is None:
        return "session complete: re-estimate or re-light"
    return {"range scan": "next: range scan", "plan": "next: plan the lamps", "captures": "next: capture",
            "estimates": "next: estimate"}[todo.name]
