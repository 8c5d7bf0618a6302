// the job page's 3D view: model.glb in three.js, with its looks (KHR_materials_variants).
import { STAGES, TERMINAL, state, $, el, authHeaders, ApiError, api, explain, notice, fmtSeconds, age, duration, progressBar, blobUrl, followEvents, jobLabel } from "./common.js";

// KHR_materials_variants for the GLTFLoader, which has no plugin for it (after three.js's example
// webgl_loader_gltf_variants): the root lists the looks, each primitive maps looks to materials. After
// loading, gltf.userData.variants holds the names and gltf.userData.selectVariant(i) switches the materials.
class MaterialsVariantsPlugin {
  constructor(parser) { this.parser = parser; this.name = "KHR_materials_variants"; this.ticket = 0; }

  afterRoot(gltf) {
    const parser = this.parser;
    const ext = (parser.json.extensions || {})[this.name];
    if (!ext || !Array.isArray(ext.variants)) return null;
    const meshes = [];
    gltf.scene.traverse((mesh) => {
      const ref = mesh.isMesh ? parser.associations.get(mesh) : null;
      if (!ref || ref.meshes === undefined || ref.primitives === undefined) return;
      const primitive = parser.json.meshes[ref.meshes].primitives[ref.primitives];
      const mappings = ((primitive.extensions || {})[this.name] || {}).mappings || [];
      mesh.userData.variantMaterials = new Map(mappings.flatMap((m) => (m.variants || []).map((v) => [v, m.material])));
      mesh.userData.originalMaterial = mesh.material;
      meshes.push(mesh);
    });
    gltf.userData.variants = ext.variants.map((v, i) => v.name || `look ${i + 1}`);
    // resolves true once every mesh wears look `index`, false if another call came after this one
    gltf.userData.selectVariant = async (index) => {
      const ticket = ++this.ticket;
      const materials = await Promise.all(meshes.map((mesh) => {
        const m = mesh.userData.variantMaterials.get(index);
        return m === undefined ? null : parser.getDependency("material", m);
      }));
      if (ticket !== this.ticket) return false;
      meshes.forEach((mesh, i) => {
        if (materials[i]) { mesh.material = materials[i]; parser.assignFinalMaterial(mesh); }
        else mesh.material = mesh.userData.originalMaterial;
      });
      return true;
    };
    return null;
  }
}

// the look selector over the viewer, for a model with variants; the first look (the default materials) is shown
async function showVariants(box, gltf, draw) {
  const bar = $("#variant-bar");
  const select = $("#variant-select");
  const names = gltf.userData.variants || [];
  if (!bar || !select || !names.length) return;
  await gltf.userData.selectVariant(0);
  select.replaceChildren(...names.map((name, i) => el("option", { value: String(i) }, name)));
  select.value = "0";
  box.dataset.variant = names[0];
  bar.hidden = false;
  select.addEventListener("change", async () => {
    const index = Number(select.value);
    delete box.dataset.variant;
    try {
      if (!(await gltf.userData.selectVariant(index))) return;
      draw();
      box.dataset.variant = names[index];
    } catch (err) { notice(`The look ${names[index]} cannot be shown (${err.message}).`); }
  });
}

export async function showModel(url) {
  const box = $("#viewer");
  if (!box) return;
  const THREE = await import("three");
  const { GLTFLoader } = await import("three/addons/loaders/GLTFLoader.js");
  const { OrbitControls } = await import("three/addons/controls/OrbitControls.js");
  const data = await (await api(url)).arrayBuffer();
  const width = box.clientWidth || 480;
  const height = Math.max(240, Math.round(width * 0.6));
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
  } catch (err) {
    box.textContent = "This browser cannot show WebGL; download model.glb instead.";
    return;
  }
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height);
  renderer.setClearColor(0x2b2f36);
  box.replaceChildren(renderer.domElement);
  const scene = new THREE.Scene();
  scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.0));
  const sun = new THREE.DirectionalLight(0xffffff, 1.5);
  sun.position.set(2, 3, 4);
  scene.add(sun);
  const loader = new GLTFLoader().register((parser) => new MaterialsVariantsPlugin(parser));
  const gltf = await new Promise((resolve, reject) => loader.parse(data, "", resolve, reject));
  scene.add(gltf.scene);
  const bounds = new THREE.Box3().setFromObject(gltf.scene);
  const center = bounds.getCenter(new THREE.Vector3());
  const radius = bounds.getSize(new THREE.Vector3()).length() / 2 || 1;
  const camera = new THREE.PerspectiveCamera(40, width / height, radius / 100, radius * 100);
  camera.position.copy(center).add(new THREE.Vector3(0, radius * 0.6, radius * 2.6));
  const controls = new OrbitControls(camera, renderer.domElement);
  controls.target.copy(center);
  controls.update();
  const draw = () => renderer.render(scene, camera);
  controls.addEventListener("change", draw);
  await showVariants(box, gltf, draw);
  draw();
  box.dataset.ready = "true";
  state.stop.push(() => { controls.dispose(); renderer.dispose(); });
}
