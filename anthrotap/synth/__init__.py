"""Synthetic ground truth for people: Anny scenes rendered off-screen, with exact 2D tracks and
visibility of every vertex, and an oracle mesh source that imitates HMR errors."""

from .scene import SceneConfig, SyntheticScene, generate_scene, ground_truth_visibility
from .oracle import OracleConfig, oracle_meshes
from .render import render_scene

__all__ = [
    "OracleConfig",
    "SceneConfig",
    "SyntheticScene",
    "generate_scene",
    "ground_truth_visibility",
    "oracle_meshes",
    "render_scene",
]
