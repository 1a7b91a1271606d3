"""Official Foxglove JSON schemas (MIT, Foxglove Technologies Inc; see README.md here)
that the recorder embeds in its Foxglove channels. Data only: load them with
:func:`recorder.schemas.foxglove_schema`."""
