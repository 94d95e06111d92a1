// The console's sensor-panel worker: the same WASM module as the page, started in its worker
// role (web/app/src/app/map_worker.rs), so that the map stream and the eight panels are
// handled off the page's thread.
import init, { map_worker_main } from "./pkg/pptac_web.js";

await init();
map_worker_main();
