"""MediaPipe's hand models: the code lives in `contactart_data.hand.mediapipe_models` (the video operator and
the model package's MediaPipe initial hand both use it); this module keeps the set-up entry point
`python -m contactart_data.record.mediapipe_models` and the names record imports."""

from __future__ import annotations

import sys

from contactart_data.hand.mediapipe_models import (  # noqa: F401
    CACHE_ENV,
    MODEL_FILES,
    MODEL_WHEEL,
    TASK_NAME,
    WHEEL_ENV,
    WHEEL_PLATFORM,
    WHEEL_PYTHON,
    MediaPipeModelError,
    build_hand_landmarker_task,
    download_wheel,
    ensure_hand_landmarker_task,
    main,
    model_cache_dir,
    models_from_wheel,
    read_task,
    task_bytes,
)

if __name__ == "__main__":
    sys.exit(main())
