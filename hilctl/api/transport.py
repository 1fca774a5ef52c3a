"""The HTTP protocol the service is served with: uvicorn's httptools one, whose own refusals
are JSON with a ``message`` like every other answer of the API.

uvicorn answers a request it cannot parse (a ``Content-Length: -1``, a malformed request line or
header) itself, before the app sees it, with a plain-text 400; a client reading ``message`` from
every refusal met text instead.
"""

from __future__ import annotations

from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol

from hilctl.api.guard import SECURITY_HEADERS, refusal_body


class JsonRefusalsProtocol(HttpToolsProtocol):
    def send_400_response(self, msg: str) -> None:
        body = refusal_body(f"the request is not valid HTTP: {msg}")
        head = [b"HTTP/1.1 400 Bad Request\r\n"]
        for name, value in [*self.server_state.default_headers, *SECURITY_HEADERS,
                            (b"content-type", b"application/json"),
                            (b"content-length", str(len(body)).encode()),
                            (b"connection", b"close")]:
            head.append(name + b": " + value + b"\r\n")
        self.transport.write(b"".join([*head, b"\r\n", body]))
        self.transport.close()
