"""What the native-backend tests need: the C compiler the builder itself would use.

``need_compiler()`` skips (with the reason, printed in the summary by ``-ra``) only where the builder
finds no compiler at all ($CC, cc, gcc: masfdi.build_fmus.native.find_compiler); a compiler that is
there but does not work fails the tests that build with it, as it fails the builder.
"""
from __future__ import annotations

import pytest

from masfdi.build_fmus import native
from masfdi.errors import BuildError


def compiler() -> str | None:
    try:
        return native.find_compiler()
    except BuildError:
        return None


def need_compiler() -> str:
    found = compiler()
    if found is None:
        pytest.skip("no C compiler ($CC, cc or gcc): the native backend cannot be built here")
    return found


skip_without_compiler = pytest.mark.skipif(compiler() is None,
                                           reason="no C compiler ($CC, cc or gcc): the native backend cannot be built here")
