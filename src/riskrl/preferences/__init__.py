"""Preferences for RA-PbRL: trajectories, trajectory embeddings and simulated teachers.

- :class:`Trajectory`: ``states`` (H + 1,) and ``actions`` (H,) int arrays, 0-based steps.
- Embeddings phi(xi) (objects with ``dim`` and ``__call__(trajectory) -> (dim,)``):
  :func:`visit_count_embedding` (additive, RA-PbRL Remark 3.2), :func:`capped_visit_embedding`
  and :func:`visited_indicator_embedding` (non-additive). They also expose a per-step
  sufficient statistic, which :mod:`riskrl.planning.trajectory` uses to plan exactly; the
  docstring of :class:`TrajectoryEmbedding` says how to write your own (and
  :func:`check_embedding` checks one).
- :class:`BradleyTerryTeacher`: o ~ Bernoulli(sigma((r1 - r2) / T)), r = <w*, phi(xi)>, with
  a mistake probability; ``prefer_features`` is the vectorised form for any embedding.
"""

from __future__ import annotations

from riskrl.preferences._embeddings import (
    CappedVisitEmbedding,
    Trajectory,
    TrajectoryEmbedding,
    VisitCountEmbedding,
    as_trajectory,
    capped_visit_embedding,
    check_embedding,
    embedding_from_spec,
    visit_count_embedding,
    visited_indicator_embedding,
)
from riskrl.preferences._teacher import LINKS, BradleyTerryTeacher, link_function

__all__ = [
    "Trajectory",
    "TrajectoryEmbedding",
    "VisitCountEmbedding",
    "CappedVisitEmbedding",
    "as_trajectory",
    "visit_count_embedding",
    "capped_visit_embedding",
    "visited_indicator_embedding",
    "embedding_from_spec",
    "check_embedding",
    "BradleyTerryTeacher",
    "LINKS",
    "link_function",
]
