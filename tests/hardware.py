"""What this machine can run: tests of bf16 itself are skipped where the CPU cannot run bf16 LSTMs."""

import pytest

from peecctl.core.learning.agents.networks import bf16_runs

needs_bf16 = pytest.mark.skipif(not bf16_runs("cpu"), reason="this CPU cannot run bf16 LSTMs (oneDNN needs AVX-512)")
