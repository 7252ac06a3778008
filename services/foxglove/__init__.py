"""Foxglove: the arm in 3-D, live (``moirs foxglove``) and in recordings (the recorder's option).

- :mod:`.messages`: ``foxglove.FrameTransforms`` / ``foxglove.SceneUpdate`` from moirs samples,
  with foxglove-sdk's JSON Schemas (``schemas/``);
- :mod:`.service`: ``moirs foxglove``, a foxglove-sdk WebSocket server;
- :mod:`.layout`: the shipped layout ``layouts/moirs.json``.
"""
