"""An OpenVLA-style server written the way OpenVLA's ``vla-scripts/deploy.py`` is (openvla/openvla,
commit 21863b9): ``json_numpy.patch()``, FastAPI, ``app.post("/act")(self.predict_action)`` taking the
JSON payload as ``Dict[str, Any]`` (image, instruction, unnorm_key; or ``{"encoded": str}``), answering
``JSONResponse(action)`` (json-numpy) and ``"error"`` on any exception. The model is replaced by a
scripted one (no torch): the instruction picks the 7-D action.

Run: ``python tests/openvla_deploy_server.py PORT`` (prints ``READY`` when serving).
"""

# ruff: noqa: E402  (json_numpy.patch() comes first, as in deploy.py)
import json_numpy

json_numpy.patch()
import json
import logging
import sys
import traceback
from typing import Any, Dict  # noqa: UP035  (as deploy.py writes it)

import numpy as np
import uvicorn
from fastapi import FastAPI
from fastapi.responses import JSONResponse

ACTIONS = {
    "stay": np.array([0.1, 0.2, -0.1, 0.0, 0.05, -0.05, 1.0], dtype=np.float64),
    "lunge": np.array([5.0, 0.2, -0.1, 0.0, 0.05, -0.05, 1.0], dtype=np.float64),  # joint 0 far out of bounds
}


class ScriptedOpenVLAServer:
    def predict_action(self, payload: Dict[str, Any]) -> str:  # noqa: UP006
        try:
            if double_encode := "encoded" in payload:
                assert len(payload.keys()) == 1, "Only uses encoded payload!"
                payload = json.loads(payload["encoded"])
            image, instruction = payload["image"], payload["instruction"]
            unnorm_key = payload.get("unnorm_key", None)
            assert isinstance(image, np.ndarray) and image.ndim == 3, "image must be an (H, W, 3) array"
            assert unnorm_key in (None, "bridge_orig")
            action = ACTIONS[instruction]  # KeyError for anything else: deploy.py's "error" answer
            if double_encode:
                return JSONResponse(json_numpy.dumps(action))
            else:
                return JSONResponse(action)
        except:  # noqa: E722
            logging.error(traceback.format_exc())
            return "error"

    def run(self, host: str = "127.0.0.1", port: int = 8000) -> None:
        self.app = FastAPI()
        self.app.post("/act")(self.predict_action)
        config = uvicorn.Config(self.app, host=host, port=port, log_level="warning")
        server = uvicorn.Server(config)
        original = server.startup

        async def startup(sockets=None) -> None:
            await original(sockets)
            print("READY", flush=True)

        server.startup = startup
        server.run()


if __name__ == "__main__":
    ScriptedOpenVLAServer().run(port=int(sys.argv[1]))
