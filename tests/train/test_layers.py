"""The data layer runs in spawned DataLoader workers: importing it must not import the student's model code."""

from __future__ import annotations

import subprocess
import sys


def test_importing_the_data_layer_imports_neither_transformers_nor_timm():
    code = ("import sys\nimport glad_train.data\n"
            "print(sorted(name for name in ('transformers', 'timm', 'glad_train.model.univla')\n"
            "             if name in sys.modules))")
    shown = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert shown.strip() == "[]"
