"""Found while doing the controller study (issue 3): ISMC accepts K0 = 0, the issue says K0 > 0.

Failing on purpose until controller/ismc.py validates K0 with gt=0 (it uses ge=0); owner: the
controller author. ismc_plus (controller/ismc_plus.py) already rejects K0 = 0.
"""
import pytest

from controller.errors import ParameterError
from controller.ismc import ISMCParams


def test_ismc_rejects_zero_K0():
    with pytest.raises(ParameterError, match="K0 must be > 0"):
        ISMCParams(K0=0.0)
