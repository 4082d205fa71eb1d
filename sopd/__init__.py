"""sopd: command line, tiny model presets, the ad hoc query tool and the demo."""
