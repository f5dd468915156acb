"""AnthroTAP: pseudo-labelled point tracks from videos of people.

Algorithms only (no orchestration): see ``docs/architecture.md`` for the modules and the
conventions (camera frame x right / y down / z forward in metres; pixel centres at integers;
tracks (N, T, 2) points-major).
"""

__version__ = "0.1.0"
