"use strict";
// Loads the tileset or model named in the query, frames it, waits until everything is loaded and
// drawn for a few frames, and leaves what it saw in window.viewerResult for check.mjs.

// The clear colour: the blank-canvas check counts the pixels that differ from it.
const BACKGROUND = [38, 42, 50];
// Frames everything must have been loaded for before the picture counts as final.
const SETTLED_FRAMES = 8;

function frame(scene, bs) {
  const center = bs.center;
  // A set in a local frame sits at the earth's centre, where east-north-up is undefined: its
  // own z is up there. A georeferenced one is framed in its east-north-up.
  const up =
    Cesium.Cartesian3.magnitude(center) > 1e5
      ? Cesium.Ellipsoid.WGS84.geodeticSurfaceNormal(center, new Cesium.Cartesian3())
      : Cesium.Cartesian3.clone(Cesium.Cartesian3.UNIT_Z);
  let east = Cesium.Cartesian3.cross(Cesium.Cartesian3.UNIT_Z, up, new Cesium.Cartesian3());
  if (Cesium.Cartesian3.magnitude(east) < 1e-6) {
    east = Cesium.Cartesian3.clone(Cesium.Cartesian3.UNIT_X);
  }
  Cesium.Cartesian3.normalize(east, east);
  const north = Cesium.Cartesian3.cross(up, east, new Cesium.Cartesian3());
  // From the south-east, 35° down: the façades and the roofs both show.
  const offset = new Cesium.Cartesian3();
  Cesium.Cartesian3.add(offset, Cesium.Cartesian3.multiplyByScalar(east, 0.55, new Cesium.Cartesian3()), offset);
  Cesium.Cartesian3.add(offset, Cesium.Cartesian3.multiplyByScalar(north, -0.65, new Cesium.Cartesian3()), offset);
  Cesium.Cartesian3.add(offset, Cesium.Cartesian3.multiplyByScalar(up, 0.6, new Cesium.Cartesian3()), offset);
  Cesium.Cartesian3.normalize(offset, offset);
  const eye = Cesium.Cartesian3.add(
    center,
    Cesium.Cartesian3.multiplyByScalar(offset, bs.radius * 1.9, new Cesium.Cartesian3()),
    new Cesium.Cartesian3(),
  );
  const direction = Cesium.Cartesian3.normalize(
    Cesium.Cartesian3.subtract(center, eye, new Cesium.Cartesian3()),
    new Cesium.Cartesian3(),
  );
  const right = Cesium.Cartesian3.normalize(
    Cesium.Cartesian3.cross(direction, up, new Cesium.Cartesian3()),
    new Cesium.Cartesian3(),
  );
  const camUp = Cesium.Cartesian3.cross(right, direction, new Cesium.Cartesian3());
  scene.camera.setView({ destination: eye, orientation: { direction, up: camUp } });
}

// Coverage (share of pixels unlike the background) and the spread of luminance over them.
function measure(canvas) {
  const copy = document.createElement("canvas");
  copy.width = canvas.width;
  copy.height = canvas.height;
  const ctx = copy.getContext("2d");
  ctx.drawImage(canvas, 0, 0);
  const px = ctx.getImageData(0, 0, copy.width, copy.height).data;
  let covered = 0;
  let sum = 0;
  let sum2 = 0;
  for (let i = 0; i < px.length; i += 4) {
    const d =
      Math.abs(px[i] - BACKGROUND[0]) + Math.abs(px[i + 1] - BACKGROUND[1]) + Math.abs(px[i + 2] - BACKGROUND[2]);
    if (d > 24) {
      const y = 0.2126 * px[i] + 0.7152 * px[i + 1] + 0.0722 * px[i + 2];
      covered += 1;
      sum += y;
      sum2 += y * y;
    }
  }
  const mean = covered ? sum / covered : 0;
  const std = covered ? Math.sqrt(Math.max(0, sum2 / covered - mean * mean)) : 0;
  return { width: copy.width, height: copy.height, coverage: covered / (px.length / 4), std };
}

async function main() {
  const params = new URLSearchParams(location.search);
  // No ion: nothing may be fetched from outside the loopback server.
  Cesium.Ion.defaultAccessToken = "";
  const widget = new Cesium.CesiumWidget("view", {
    globe: false,
    baseLayer: false,
    skyBox: false,
    skyAtmosphere: false,
    // The check reads the canvas back after the frame is presented.
    contextOptions: { webgl: { preserveDrawingBuffer: true } },
  });
  const scene = widget.scene;
  scene.backgroundColor = Cesium.Color.fromBytes(...BACKGROUND, 255);
  scene.fog.enabled = false;
  // The sun's direction depends on the date and, for a local frame, means nothing: light from
  // the camera instead.
  scene.light = new Cesium.DirectionalLight({ direction: Cesium.Cartesian3.negate(Cesium.Cartesian3.UNIT_Z, new Cesium.Cartesian3()) });
  scene.preRender.addEventListener(() => {
    Cesium.Cartesian3.clone(scene.camera.directionWC, scene.light.direction);
  });

  let loaded;
  let bs;
  if (params.has("tileset")) {
    const tileset = await Cesium.Cesium3DTileset.fromUrl(params.get("tileset"), { maximumScreenSpaceError: 1 });
    tileset.tileFailed.addEventListener((e) => console.error(`tile failed: ${e.url}: ${e.message}`));
    scene.primitives.add(tileset);
    bs = tileset.boundingSphere;
    loaded = () => tileset.tilesLoaded;
  } else if (params.has("model")) {
    const model = await Cesium.Model.fromGltfAsync({
      url: params.get("model"),
      // Ready means textures too, so the picture is never taken half-textured.
      incrementallyLoadTextures: false,
    });
    scene.primitives.add(model);
    await new Promise((resolve, reject) => {
      model.readyEvent.addEventListener(resolve);
      model.errorEvent.addEventListener(reject);
    });
    bs = model.boundingSphere;
    loaded = () => model.ready;
  } else {
    throw new Error("give ?tileset=URL or ?model=URL");
  }
  frame(scene, bs);
  let settled = 0;
  let frames = 0;
  await new Promise((resolve) => {
    const remove = scene.postRender.addEventListener(() => {
      frames += 1;
      settled = loaded() ? settled + 1 : 0;
      if (settled >= SETTLED_FRAMES) {
        remove();
        resolve();
      }
    });
  });
  window.viewerResult = { frames, ...measure(widget.canvas) };
}

main().catch((e) => {
  // Cesium's messages carry the minified stacks after "Original stack": the lines before say it.
  const lines = String(e && e.message ? e.message : e).split("\n");
  const end = lines.findIndex((l) => l.startsWith("Original stack"));
  const error = lines.slice(0, end < 0 ? lines.length : end).join(" | ");
  console.error(`viewer: ${error}`);
  window.viewerResult = { error };
});
