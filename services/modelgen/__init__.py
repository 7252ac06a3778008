"""The model-generation service: each detected sequence becomes URDF, SRDF, info and limits.

It listens on ``moirs/{robot}/discovery/sequence`` and publishes, atomically per model, on
``moirs/{robot}/model/urdf`` (XML), ``.../model/srdf`` (XML), ``.../model/info`` (JSON) and
``.../model/limits`` (YAML), each a put on change plus a queryable for the latest. Models
are cached by model id, so plugging back a known arm costs nothing.
"""
