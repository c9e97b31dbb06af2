"""The web server: FastAPI app, hub, security, routes, stream, viser view and proxy."""
