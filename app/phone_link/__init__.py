"""The car-side phone's link: endpoint, schema, authentication (docs/phone-link.md).

* :mod:`~app.phone_link.server` -- :class:`PhoneLinkServer`, the HTTPS/WebSocket/POST/UDP
  endpoint the flight process runs in its event loop, and the aiohttp app.
* :mod:`~app.phone_link.core` -- :class:`PhoneLinkCore`, transport-free: frames in,
  validated measurements on the vehicle clock and signed replies out.
* :mod:`~app.phone_link.schema` -- the wire messages (pydantic); ``protocol`` -- the
  sender's side; ``auth``, ``clock``, ``validate``, ``reasons`` -- the checks;
  ``tls``, ``pairing`` -- certificate, pairing URL and QR; ``monitor`` -- the CLI view.
"""
