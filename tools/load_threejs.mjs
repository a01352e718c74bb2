// Loads a GLB with three.js' GLTFLoader (as a web viewer would) and prints what it found, as JSON.
import { readFileSync } from "node:fs";
import { GLTFLoader } from "three/examples/jsm/loaders/GLTFLoader.js";
const data = readFileSync(process.argv[2]);
const buf = data.buffer.slice(data.byteOffset, data.byteOffset + data.byteLength);
new GLTFLoader().parse(buf, "", (gltf) => {
  let skinned = null;
  gltf.scene.traverse((o) => { if (o.isSkinnedMesh) skinned = o; });
  const out = { skinned: !!skinned, bones: skinned ? skinned.skeleton.bones.length : 0,
    vertices: skinned ? skinned.geometry.attributes.position.count : 0,
    animations: gltf.animations.map((a) => ({ name: a.name, duration: a.duration, tracks: a.tracks.length })),
    root: skinned ? skinned.skeleton.bones[0].name : null };
  console.log(JSON.stringify(out));
}, (err) => { console.error("ERROR", err); process.exit(1); });
