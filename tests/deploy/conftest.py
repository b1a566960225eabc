"""The deployment tests: Dockerfile, compose, Kubernetes, Prometheus and Grafana files."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
