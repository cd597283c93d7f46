"""`zcam live`: a local bring-up page in the browser, served by starlette on uvicorn (the `live`
extra).

    analysis   one frame's statistics, its point source, and the preview the page paints
    feed       LiveFrame, the frame sources' interface, and the hub that hands frames to pages
    camera     the camera as a frame source (capture loop, exposure and gain)
    follow     a run folder that `zcam acquire` is writing, as a frame source
    stage      the page's way to the stage: through the port's owner, or as its owner
    session    everything one `zcam live` holds, and what the page may ask of it
    server     the ASGI app: the token, the origin check, the routes and the WebSocket
    static/    the page itself (HTML, JavaScript, CSS), served as it is

The package sits beside `workflows` in the rig's layers: it uses the devices, the plan's checks
and the run storage, and only `rig.cli.live` imports it.
"""
