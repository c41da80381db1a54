import os
import sys

# MuJoCo's renderer (videos, the render checks) needs a headless GL outside a desktop session;
# EGL is the one that works here (osmesa also does). The Makefile exports the same default.
os.environ.setdefault("MUJOCO_GL", "egl")

from hipjax.cli import main

sys.exit(main())
