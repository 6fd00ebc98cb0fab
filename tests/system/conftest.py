"""Everything under tests/system starts real processes of the project: marked `system`."""

import pytest


def pytest_collection_modifyitems(items):
    for item in items:
        if "/tests/system/" in str(item.fspath):
            item.add_marker(pytest.mark.system)
