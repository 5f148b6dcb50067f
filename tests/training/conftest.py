"""Fixtures for the training tests."""

from __future__ import annotations

import pytest

from training.config import LearnerConfig


@pytest.fixture
def small_config() -> LearnerConfig:
    """Table 1 constraints with small networks and batches, so tests take milliseconds."""
    return LearnerConfig(
        hidden_sizes=(32, 32, 32),
        sequences_per_batch=8,
        retrace_steps=5,
        num_action_samples=6,
        critic_lr=1e-3,
        actor_lr=1e-4,
    )
