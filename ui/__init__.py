"""The user interface: settings (``properties``) and panels (``panels``).

``properties`` registers before the operators (they read it) and ``panels`` after them (they
draw their buttons); the root ``__init__`` calls them in that order.
"""
from . import panels, properties  # noqa: F401
