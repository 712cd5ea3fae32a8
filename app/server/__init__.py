"""The live demo's server.

- ``app``: ``serve`` (what ``python -m app serve`` runs): the main port, the scene, the supervised loop.
- ``protocol``: the commands, results, events and snapshots between the web side and the loop.
- ``session``: the 1 kHz loop (``LiveSession``); ``remote``: the same in a supervised process.
- ``runlog``: run logs; ``state``: what the web side shares.
- ``api``: the HTTP API (schemas and one router per tag); ``scene``: the viser scene.
- ``security`` and ``proxy``: Host/Origin/token checks, and the scene under ``/scene`` on the main port.
- ``columns``, ``events``, ``export``, ``hold``: the run logs' column table, the events' words, the
  MCAP and figure exports, and the held reference of "stop trajectory".
"""

from app.resources import resource_dir

#: The landing page's files (the installed package data, or the repository's static/).
STATIC_DIR = resource_dir("static")

__all__ = ["STATIC_DIR"]
