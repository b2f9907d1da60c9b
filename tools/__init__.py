"""The lab bench: moving runs between our own GPU machines (tools/README.md); not installed, not for users."""
