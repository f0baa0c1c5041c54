"""What the observatory keeps beyond the live loop: the event journal, provenance, the telemetry
database and the alarm rules (docs/telemetry.md)."""
