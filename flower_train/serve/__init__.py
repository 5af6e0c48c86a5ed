"""Serving a FlowerPolicy checkpoint to evaluation loops in other processes or on other machines.

    python -m flower_train.serve --checkpoint RUN/final --host 127.0.0.1 --port 8000   # server.py
    PolicyClient("http://127.0.0.1:8000").predict_action(frames, instruction, dataset=name)  # client.py

    protocol.py  the wire format (HTTP/1.1 + MessagePack), request checks and limits; no torch
    server.py    PolicyServer (standard library HTTP server, one model call at a time) and the command line
    client.py    PolicyClient (standard library HTTP client + msgpack + numpy; no torch)

docs/serving.md describes the protocol, the limits and an evaluation loop.
"""
