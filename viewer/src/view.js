// The 3D view: a baked point cloud drawn as depth-tested disks oriented by each point's
// normal and sized from the cloud's spacing, so a surface reads without holes; orbit
// controls; the colour channel and the disk size switch without reloading.
import {
  BufferAttribute,
  Color,
  GLSL3,
  PerspectiveCamera,
  Points,
  RawShaderMaterial,
  Scene,
  Vector2,
  Vector3,
  WebGLRenderer,
} from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';

export const BACKGROUND = 0x2b2f36;
export const CHANNELS = ['baked', 'ao', 'input'];

const vertexShader = `
precision highp float;
uniform mat4 modelViewMatrix;
uniform mat4 projectionMatrix;
uniform mat3 normalMatrix;
uniform float radius;
uniform float pixelsPerUnit;
uniform int channel;
uniform float bakeValue;
in vec3 position;
in vec3 normal;
in vec4 color;
in float _ao;
out vec3 vColor;
out vec3 vNormal;
void main() {
  vec4 view = modelViewMatrix * vec4(position, 1.0);
  gl_Position = projectionMatrix * view;
  gl_PointSize = clamp(2.0 * radius * pixelsPerUnit / max(-view.z, 1e-9), 1.0, 96.0);
  vNormal = normalize(normalMatrix * normal);
  // COLOR_0 is the input colour times the brightness b = 1 - value (1 - AO) (SPEC section 2).
  float brightness = 1.0 - bakeValue * (1.0 - _ao);
  vec3 rgb = color.rgb;
  if (channel == 1) rgb = vec3(_ao);
  if (channel == 2) rgb = min(color.rgb / max(brightness, 1e-3), vec3(1.0));
  vColor = rgb;
}`;

const fragmentShader = `
precision highp float;
in vec3 vColor;
in vec3 vNormal;
out vec4 fragColor;
vec3 linearToSrgb(vec3 c) {
  return mix(c * 12.92, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
}
void main() {
  // The sprite's pixel as a point of the disk's plane, seen along the view axis: inside the
  // disk when that point lies within the unit radius.
  vec2 d = vec2(gl_PointCoord.x * 2.0 - 1.0, 1.0 - gl_PointCoord.y * 2.0);
  float nz = vNormal.z < 0.0 ? min(vNormal.z, -0.25) : max(vNormal.z, 0.25);
  float w = -(vNormal.x * d.x + vNormal.y * d.y) / nz;
  if (dot(d, d) + w * w > 1.0) discard;
  fragColor = vec4(linearToSrgb(clamp(vColor, 0.0, 1.0)), 1.0);
}`;

/** The median nearest-neighbour spacing from the report, else a guess from the bounds. */
function spacingOf(geometry, report) {
  const measured = report?.params?.spacing;
  if (Number.isFinite(measured) && measured > 0) return measured;
  geometry.computeBoundingBox();
  const size = geometry.boundingBox.getSize(new Vector3());
  const area = 2 * (size.x * size.y + size.y * size.z + size.z * size.x);
  const count = Math.max(geometry.attributes.position.count, 1);
  return Math.sqrt(area / 2 / count) || 1;
}

export class View {
  constructor(canvas) {
    this.canvas = canvas;
    this.renderer = new WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(window.devicePixelRatio);
    this.scene = new Scene();
    this.scene.background = new Color(BACKGROUND);
    this.camera = new PerspectiveCamera(40, 1, 0.01, 100);
    this.controls = new OrbitControls(this.camera, canvas);
    this.controls.addEventListener('change', () => this.render());
    this.points = null;
    this.spacing = 1;
    this.material = new RawShaderMaterial({
      glslVersion: GLSL3,
      vertexShader,
      fragmentShader,
      uniforms: {
        radius: { value: 1 },
        pixelsPerUnit: { value: 1 },
        channel: { value: 0 },
        bakeValue: { value: 1 },
      },
    });
    this.sizeInSpacings = 2.5;
    new ResizeObserver(() => this.resize()).observe(canvas);
    this.resize();
  }

  resize() {
    const { clientWidth: width, clientHeight: height } = this.canvas;
    if (width === 0 || height === 0) return;
    this.renderer.setSize(width, height, false);
    this.camera.aspect = width / height;
    this.camera.updateProjectionMatrix();
    this.render();
  }

  /** Shows a baked GLB (an ArrayBuffer) with the job's report. */
  async load(glb, report) {
    const gltf = await new GLTFLoader().parseAsync(glb, '');
    let found = null;
    gltf.scene.traverse((o) => {
      if (!found && o.isPoints) found = o;
    });
    if (!found) throw new Error('the result holds no POINTS primitive');
    const geometry = found.geometry;
    if (!geometry.attributes._ao) {
      geometry.setAttribute('_ao', new BufferAttribute(new Float32Array(geometry.attributes.position.count).fill(1), 1));
    }
    if (this.points) {
      this.scene.remove(this.points);
      this.points.geometry.dispose();
    }
    // Positions relative to the node's translation (a scan's offset stays out of f32).
    this.points = new Points(geometry, this.material);
    this.scene.add(this.points);
    this.spacing = spacingOf(geometry, report);
    this.material.uniforms.bakeValue.value = report?.params?.value ?? 1;
    this.setUp(report?.params?.up === 'z' ? 'z' : 'y');
  }

  /** Looks at the whole cloud from the front, a little above, with `axis` up. */
  setUp(axis) {
    this.up = axis;
    if (!this.points) return;
    const geometry = this.points.geometry;
    geometry.computeBoundingSphere();
    const { center, radius } = geometry.boundingSphere;
    const r = radius || 1;
    const front = axis === 'z' ? new Vector3(0.35, -1, 0.45) : new Vector3(0.35, 0.45, 1);
    const distance = r / Math.sin((this.camera.fov * Math.PI) / 360);
    this.camera.up.set(0, axis === 'z' ? 0 : 1, axis === 'z' ? 1 : 0);
    this.camera.position.copy(center).addScaledVector(front.normalize(), distance);
    this.camera.near = r * 1e-3;
    this.camera.far = distance + 4 * r;
    this.camera.updateProjectionMatrix();
    this.controls.target.copy(center);
    this.controls.update();
    this.render();
  }

  setChannel(name) {
    this.material.uniforms.channel.value = Math.max(CHANNELS.indexOf(name), 0);
    this.render();
  }

  /** The disk radius, in multiples of the cloud's spacing. */
  setSize(spacings) {
    this.sizeInSpacings = spacings;
    this.render();
  }

  render() {
    const uniforms = this.material.uniforms;
    uniforms.radius.value = this.spacing * this.sizeInSpacings;
    const height = this.renderer.getDrawingBufferSize(new Vector2()).y;
    uniforms.pixelsPerUnit.value = (this.camera.projectionMatrix.elements[5] * height) / 2;
    this.renderer.render(this.scene, this.camera);
  }
}
