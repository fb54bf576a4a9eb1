"""virtual_bus package."""
