"""The web server: the FastAPI app (``app``), the hub, request models and documented answers,
security (token, origin, lease), the body-size limit, one router per resource (``routes/``),
the stream, the recorder and experiment runner, the viser view and proxy, ``sealab serve``."""
