"""Preloaded into Yade with ``-L calib_yade_quiet`` (runs inside Yade's Python).

Yade 2023.02a's launcher starts a TCP Python prompt (port 9000 and up) and
an XML-RPC info server (port 21000 and up) on every interface before it runs
a script, and offers no flag to switch them off. A batch run needs neither:
this module patches ``yade.remote.runServers`` into a no-op as soon as
``yade.remote`` is imported, so that parallel runs open no ports at all.
If a future Yade moves the servers elsewhere the patch simply does nothing
and Yade falls back to its own search for free ports.
"""

import importlib.abc
import importlib.machinery
import sys


class _QuietRemote(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != "yade.remote":
            return None
        sys.meta_path.remove(self)
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is None or spec.loader is None:
            return spec
        run_module = spec.loader.exec_module

        def exec_module(module):
            run_module(module)
            module.runServers = lambda *args, **kwargs: None

        spec.loader.exec_module = exec_module
        return spec


sys.meta_path.insert(0, _QuietRemote())
