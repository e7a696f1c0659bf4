"""Makes the packages named in ``$BLOCKED_IMPORTS`` (comma-separated) unimportable, as where they are not
installed. Put this folder on a subprocess's PYTHONPATH (spawned children inherit it)."""

import os
import sys

BLOCKED = {name for name in os.environ.get("BLOCKED_IMPORTS", "").split(",") if name}


class Blocker:
    """A meta-path finder that refuses the blocked packages and their submodules."""

    def find_spec(self, name, path=None, target=None):
        if name.partition(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by tests/blocked)", name=name)
        return None


sys.meta_path.insert(0, Blocker())
