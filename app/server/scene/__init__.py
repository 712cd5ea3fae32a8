"""The live 3D scene (viser): meshes from the MuJoCo model, per-client force handles, the GUI.

- ``meshes``: MuJoCo geoms to viser meshes, body frames, force arrows (created once, then moved).
- ``handles``: every browser's own drag gizmos and spring stiffness.
- ``gui``: the shared control panel and its sync with the session.
- ``server``: the viser server and the update loop.
"""

from app.server.scene.server import SceneServer

__all__ = ["SceneServer"]
