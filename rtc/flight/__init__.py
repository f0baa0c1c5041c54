"""The flight recorder: every frame of the loop's streams, continuously, compressed, rotated, kept
to a size and an age, with the frames around each event kept beyond that (docs/telemetry.md).

`recorder.FlightRecorder` records, `reader.load` reads a time window back as recordings,
`keep.Keeper` keeps the frames around triggers, `life.Flight` runs them inside the logger.
"""
