"""Model presets and loading: tiny random Qwen-VL models built offline, and one loader for all."""
