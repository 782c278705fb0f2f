"""The localizer (MoPT base + ActiveMoPT multi-view adaptation), its losses, the frozen
feature cache and checkpoints.  See docs/interfaces.md for the contracts."""
