"""The command layer: each module parses options, calls the library, and prints."""
