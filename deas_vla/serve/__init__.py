"""``deas-vla serve``: the guided policy behind the servers robots already talk to.

* :mod:`deas_vla.serve.lerobot`: LeRobot's own async-inference ``PolicyServer`` (gRPC) with the
  ``deas`` policy type admitted and the request bytes loaded without executing code.
* :mod:`deas_vla.serve.gr00t`: Isaac-GR00T's policy-server protocol (ZeroMQ request/reply; N1.5
  ``get_action`` / ``get_modality_config`` / ``ping``, N1.6 / N1.7 ``PolicyServer`` requests),
  answering with the best-of-N chunk, around a local policy or in front of a GR00T server.
* :mod:`deas_vla.serve.wire`: GR00T's three wire formats, decoded without pickle.

Nothing here imports zmq, grpc or lerobot until a server starts.
"""
