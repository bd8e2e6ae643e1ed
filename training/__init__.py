"""fwm package."""
