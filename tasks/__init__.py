"""Prefect tasks, one per pipeline stage; each reads its inputs from the Zarr cache by key and
writes its result there, passing only small :class:`~tasks.refs.StageRef` objects."""
