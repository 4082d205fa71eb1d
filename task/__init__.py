"""The social-navigation task: the five-part answer format, dataset converters, synthetic scenes
and the task metrics. No model code: importable without torch."""
