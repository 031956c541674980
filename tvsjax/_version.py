"""The package version, in its own module so that any module can read it without importing the
package facade (`tvsjax/__init__.py`)."""

__version__ = "0.1.0"
