"""The ``lcest`` command line: thin click commands over the library."""
