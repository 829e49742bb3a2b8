"""The default install has no torch: nothing on its code paths imports torch or transformers at import time."""

import subprocess
import sys


def test_default_install_paths_do_not_import_torch():
    code = ("import sys, app.cli, novaplan_core.backends.registry, novaplan_core.models.sam3, "
            "novaplan_core.models.depth, novaplan_core.models.tiny, novaplan_core.bench.models, "
            "novaplan_core.planning.loop, novaplan_core.perception.segmenters; "
            "print(sorted(m for m in ('torch', 'transformers') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"
