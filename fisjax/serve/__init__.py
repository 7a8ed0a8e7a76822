"""Serving a trained policy to a robot over openpi's websocket protocol (:mod:`fisjax.protocol`).

    python -m fisjax.serve --workdir runs/tiny            # ws://127.0.0.1:8000
    fisjax.serve.serve(fisjax.load_policy("runs/tiny"))   # the same from Python

The top layer: it imports inference (and the protocol below everything); nothing imports it.
"""

from fisjax.serve.server import PolicyServer, Session, serve

__all__ = ["PolicyServer", "Session", "serve"]
