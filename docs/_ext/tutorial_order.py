"""The order of the tutorials in the gallery (sphinx-gallery's ``within_subsection_order``)."""


def quickstart_first(filename: str) -> tuple[bool, str]:
    """The quickstart, then the others by file name."""
    return filename != "quickstart.py", filename
