"""The application layer: writing run directories of one-shot jobs, figures and reports, built
on the studies below it and used by the command line above it."""
