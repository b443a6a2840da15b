"""A local S3 server for the tests: moto's standalone server on a loopback port, behind a small
proxy that counts the bytes it serves per object and injects faults on request.

usage: s3_server.py [--faults FAULTS.json] [--host ADDRESS]

Prints `ready <port> <moto port>` (the proxy's port: the endpoint to use; moto's own, for
benchmarks without the proxy) and serves until its standard
input closes. FAULTS.json is a list of {"key": substring of an object key, "kind": "throttle" |
"error" | "reset" | "hold", "times": n (-1: always), "method": "GET" (the default) or another}: a
request of that method for a matching key answers 503 SlowDown, answers 500 InternalError,
breaks the connection after half of the body, or is held unanswered (never passed on) until the
faults are next replaced, then dropped; the first n times. `GET /__stats` answers
{key: {"gets": n, "bytes": n, "faults": n, "held": n, "multipart": n}} of what the proxy served
(the bytes a client took, to the MiB where it closed early; a broken answer counts half its
bytes), the faults it injected and the multipart uploads
begun; `PUT /__faults` with such a list
replaces the faults (and lets go of the held requests). The proxy listens on ADDRESS (default
127.0.0.1); moto on the loopback.
"""

import http.client
import http.server
import json
import socket
import sys
import threading

import logging

from moto.server import ThreadedMotoServer

logging.getLogger("werkzeug").setLevel(logging.ERROR)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main():
    faults = []
    if "--faults" in sys.argv:
        with open(sys.argv[sys.argv.index("--faults") + 1]) as f:
            faults = json.load(f)
    moto_port = free_port()
    moto = ThreadedMotoServer(ip_address="127.0.0.1", port=moto_port, verbose=False)
    moto.start()
    host = sys.argv[sys.argv.index("--host") + 1] if "--host" in sys.argv else "127.0.0.1"
    lock = threading.Lock()
    stats = {}
    release = [threading.Event()]

    def fault_for(key, method):
        with lock:
            for f in faults:
                if f["key"] in key and f["times"] != 0 and f.get("method", "GET") == method:
                    if f["times"] > 0:
                        f["times"] -= 1
                    return f["kind"]
        return None

    class Proxy(http.server.BaseHTTPRequestHandler):
        protocol_version = "HTTP/1.1"

        def log_message(self, *args):
            pass

        def forward(self):
            if self.path == "/__stats":
                body = json.dumps(stats).encode()
                self.send_response(200)
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            if self.path == "/__faults":
                new = json.loads(self.rfile.read(int(self.headers.get("Content-Length") or 0)) or b"[]")
                with lock:
                    faults[:] = new
                    release[0].set()
                    release[0] = threading.Event()
                self.send_response(200)
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            key = self.path.split("?")[0]
            # Listings (a GET with a query) get no faults.
            listing = self.command == "GET" and "?" in self.path.split("/")[-1]
            kind = None if listing else fault_for(key, self.command)
            if kind:
                with lock:
                    f = stats.setdefault(key, {"gets": 0, "bytes": 0})
                    f["faults"] = f.get("faults", 0) + 1
            if kind == "hold":
                self.rfile.read(int(self.headers.get("Content-Length") or 0))
                with lock:
                    f["held"] = f.get("held", 0) + 1
                    event = release[0]
                event.wait()
                self.close_connection = True
                self.connection.shutdown(socket.SHUT_RDWR)
                return
            if kind in ("throttle", "error"):
                code, name = (503, "SlowDown") if kind == "throttle" else (500, "InternalError")
                body = f"<?xml version='1.0'?><Error><Code>{name}</Code><Message>injected</Message></Error>".encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/xml")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)
                return
            length = int(self.headers.get("Content-Length") or 0)
            data = self.rfile.read(length) if length else None
            if self.command == "POST" and self.path.endswith("?uploads"):
                with lock:
                    s = stats.setdefault(key, {"gets": 0, "bytes": 0})
                    s["multipart"] = s.get("multipart", 0) + 1
            conn = http.client.HTTPConnection("127.0.0.1", moto_port, timeout=60)
            headers = {k: v for k, v in self.headers.items() if k.lower() not in ("connection",)}
            conn.request(self.command, self.path, body=data, headers=headers)
            r = conn.getresponse()
            payload = r.read()
            self.send_response(r.status)
            for k, v in r.getheaders():
                # A HEAD's length is the object's, though no body follows.
                if k.lower() not in ("connection", "transfer-encoding") and (k.lower() != "content-length" or self.command == "HEAD"):
                    self.send_header(k, v)
            if self.command != "HEAD":
                self.send_header("Content-Length", str(len(payload)))
            self.end_headers()
            counted = self.command == "GET" and r.status in (200, 206)
            if counted:
                with lock:
                    s = stats.setdefault(key, {"gets": 0, "bytes": 0})
                    s["gets"] += 1
            body = b"" if self.command == "HEAD" else payload
            if kind == "reset":
                body = payload[: len(payload) // 2]
            # The bytes the client took: a client that closes early (a demuxer seeking
            # elsewhere) is counted up to where it stopped, to the MiB.
            for at in range(0, len(body), 1 << 20):
                chunk = body[at : at + (1 << 20)]
                try:
                    self.wfile.write(chunk)
                except (BrokenPipeError, ConnectionResetError):
                    self.close_connection = True
                    return
                if counted:
                    with lock:
                        s["bytes"] += len(chunk)
            if kind == "reset":
                self.wfile.flush()
                self.connection.shutdown(socket.SHUT_RDWR)
                self.close_connection = True
                return
            conn.close()

        do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = forward

    server = http.server.ThreadingHTTPServer((host, 0), Proxy)
    server.daemon_threads = True
    threading.Thread(target=server.serve_forever, daemon=True).start()
    print(f"ready {server.server_address[1]} {moto_port}", flush=True)
    sys.stdin.read()
    server.shutdown()
    moto.stop()


if __name__ == "__main__":
    main()
