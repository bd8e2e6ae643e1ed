"""Shared pytest setup: quiet Warp (kernel-load messages) for readable test output."""

import warp as wp

wp.config.log_level = wp.LOG_WARNING
