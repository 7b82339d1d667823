"""The live side: one loop stepping every browser session through the engine's pool, sessions,
telemetry, run logs."""
