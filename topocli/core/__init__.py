"""The lowest floor: errors, atomic storage, image and occupancy I/O, free-space helpers,
provenance and the version. Imports nothing else of topocli and never imports torch."""
