"""oaworkstation: open opto-acoustic acquisition and calibration workstation.

Everything outside ``oaworkstation.gui`` is Qt-free and imports without a display.
"""

__version__ = "0.1.0"
