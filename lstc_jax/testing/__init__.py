"""Small environments of the ``envs.core`` API for tests and smoke runs of the trainer."""
