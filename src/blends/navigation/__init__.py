"""Navigation core: Earth model, mechanization, error-state filters and smoothers."""
