"""The slow tests first: spread over several workers (pytest-xdist), the minutes-long ones then
start at once and the short ones fill in beside them, rather than one long test ending the run alone."""


def pytest_collection_modifyitems(items):
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)  # stable: files' order kept within
