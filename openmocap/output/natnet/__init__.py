"""NatNet 4.1 streaming: the bitstream (:mod:`.protocol`), the server (:mod:`.server`) and
the ``openmocap stream`` command (:mod:`.command`)."""
