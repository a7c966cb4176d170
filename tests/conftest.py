"""Test-wide settings: one torch thread (2-core machine), headless MuJoCo rendering."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import torch  # noqa: E402

torch.set_num_threads(1)

# `make test` runs two workers a file at a time (pytest -n 2 --dist loadfile), handed out in collection order: the
# long end-to-end files go first, so that none of them is left running alone at the end
FIRST = ("test_demo.py", "test_demo_suites.py", "test_study.py", "test_sees.py", "test_grounding.py", "test_fsdp.py",
         "test_libero.py", "test_model.py")


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: FIRST.index(item.path.name) if item.path.name in FIRST else len(FIRST))
