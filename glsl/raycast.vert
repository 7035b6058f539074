#version 330 core
// Full-screen triangle; the fragment shader casts one ray per pixel.
out vec2 v_ndc;
void main() {
    vec2 pos = vec2(float((gl_VertexID & 1) << 2) - 1.0, float((gl_VertexID & 2) << 1) - 1.0);
    v_ndc = pos;
    gl_Position = vec4(pos, 0.0, 1.0);
}
