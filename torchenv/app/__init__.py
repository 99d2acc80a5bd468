"""The application: the command line and its commands, the demo, the batch engine (the ``app`` extra).

One module per concept: :mod:`~torchenv.app.cli` (the entry point), :mod:`~torchenv.app.options` (the options
the commands share), the commands :mod:`~torchenv.app.convert`, :mod:`~torchenv.app.bake`,
:mod:`~torchenv.app.demo`, :mod:`~torchenv.app.shade`, the demo's :mod:`~torchenv.app.contact_sheet`, and the
batch engine: :mod:`~torchenv.app.engine` (jobs, the local engine), :mod:`~torchenv.app.ray` (Ray Data),
:mod:`~torchenv.app.journal` (what a rerun group skips), :mod:`~torchenv.app.tasks` (one task's result).

Every command plans all the files it reads and writes before any work and publishes each output atomically,
through :mod:`torchenv._files`, the package's one file writer.

May import: everything below it (the library, :mod:`torchenv.io`, :mod:`torchenv.export`); never
:mod:`torchenv.testing`.
"""
