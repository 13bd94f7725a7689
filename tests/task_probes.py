"""Probe a surface task's progress rule with scripted contacts instead of simulated ones."""

from __future__ import annotations

from vtwam_gym.scene import PairContacts


def update_progress_touching(env, monkeypatch, contacts_method: str, touches, penetration: float = 0.001) -> None:
    """Run ``env.update_progress()`` as if the tool touched the object at ``touches`` [(position (3,) m, normal
    force N)], each with overlap ``penetration`` [m]: the task's ``contacts_method`` returns those contacts for
    the duration of the call."""
    contacts = PairContacts.from_touches(touches, penetration=penetration)
    monkeypatch.setattr(env, contacts_method, lambda: contacts)
    env.update_progress()
    monkeypatch.undo()
