"""Robot-facing transports: each frames bytes for one protocol and calls the session seam.

``openpi_ws``: openpi's WebSocket protocol (msgpack-numpy, metadata frame first, text frame + close
1011 on errors). The steps to add one are at the top of ``safecontract.proxy.service.robot_session``.
"""
