/* deltasim's delta robot plant as an FMI 2.0 co-simulation slave, on MuJoCo's C library.
 *
 * The same plant as deltasim's Python `DeltaPlant` (deltasim/plant.py) and the same contract as
 * docs/fmu.md: torques in (N.m, positive lifting), joint angles, velocities, platform position (mm)
 * and loop-closure error (mm) out; MuJoCo steps at 1 ms and a communication step is a whole
 * number of them; every physics step is checked against `deltasim run`'s envelope.
 *
 * What the exporter decided (robot geometry, default start position and payload, the scenario's
 * plant effects, the model files and their sha256) is read at fmi2Instantiate from
 * resources/deltasim_plant.cfg, written by deltasim/fmu/build.py. The model is resources/model/.
 *
 * Nothing here needs Python or deltasim: only libmujoco, found beside this library ($ORIGIN).
 */

#define _POSIX_C_SOURCE 200809L
#include <ctype.h>
#include <math.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "fmi2Functions.h"
#include <mujoco/mujoco.h>

#ifdef _WIN32
#include <windows.h>
#define DS_EXPORT __declspec(dllexport)
#else
#include <pthread.h>
#define DS_EXPORT __attribute__((visibility("default")))
#endif

#ifdef _WIN32
/* Windows looks for a DLL's dependencies beside the program, not beside the DLL: the slave loads
 * mujoco.dll from its own folder itself (at the first fmi2Instantiate) and calls MuJoCo through
 * these pointers. Elsewhere the dynamic linker finds libmujoco through the rpath $ORIGIN. */
#define DS_MUJOCO_FUNCTIONS(X) X(mj_loadXML) X(mj_parseXML) X(mj_compile) X(mj_deleteSpec) X(mjs_getError) X(mjs_findBody) \
  X(mjs_findElement) X(mjs_asSite) X(mjs_addBody) X(mjs_addGeom) X(mjs_setName) X(mj_name2id) X(mj_makeData) X(mj_resetData) \
  X(mj_forward) X(mj_stateSize) X(mj_deleteData) X(mj_deleteModel) X(mj_step) X(mj_fwdPosition) X(mj_getState) X(mj_setState)
#define DS_FIELD(name) __typeof__(&name) name;
static struct { DS_MUJOCO_FUNCTIONS(DS_FIELD) void (**user_warning)(const char*); int loaded; } ds_mj;
#define mj_loadXML ds_mj.mj_loadXML
#define mj_parseXML ds_mj.mj_parseXML
#define mj_compile ds_mj.mj_compile
#define mj_deleteSpec ds_mj.mj_deleteSpec
#define mjs_getError ds_mj.mjs_getError
#define mjs_findBody ds_mj.mjs_findBody
#define mjs_findElement ds_mj.mjs_findElement
#define mjs_asSite ds_mj.mjs_asSite
#define mjs_addBody ds_mj.mjs_addBody
#define mjs_addGeom ds_mj.mjs_addGeom
#define mjs_setName ds_mj.mjs_setName
#define mj_name2id ds_mj.mj_name2id
#define mj_makeData ds_mj.mj_makeData
#define mj_resetData ds_mj.mj_resetData
#define mj_forward ds_mj.mj_forward
#define mj_stateSize ds_mj.mj_stateSize
#define mj_deleteData ds_mj.mj_deleteData
#define mj_deleteModel ds_mj.mj_deleteModel
#define mj_step ds_mj.mj_step
#define mj_fwdPosition ds_mj.mj_fwdPosition
#define mj_getState ds_mj.mj_getState
#define mj_setState ds_mj.mj_setState
#define mju_user_warning (*ds_mj.user_warning)
#endif

/* glibc 2.29 and 2.35 gave exp and hypot new symbol versions (the same results, without the old
 * error-handling wrapper); linking the old ones keeps the slave's needs at MuJoCo's own (glibc 2.27). */
#if defined(__linux__) && defined(__x86_64__)
__asm__(".symver exp,exp@GLIBC_2.2.5");
__asm__(".symver hypot,hypot@GLIBC_2.2.5");
#endif

#define PHYSICS_STEP_S 0.001
#define STEP_TOLERANCE 1e-6
#define TORQUE_LIMIT_NM 500.0
#define LOOP_CLOSURE_LIMIT_M 1e-3
#define MAX_FILES 256
#define MAX_TEXT 1024
#define CONFIG_FORMAT "deltasim-fmu-native/1"
#define STATE_MAGIC "deltasim-fmu-state/2"
#define STATE_MAGIC_SIZE 24
#define CLOSED_CHAIN_NQ 34
#define DS_PI 3.14159265358979323846

/* Value references: deltasim/fmu/variables.py's table, in its order. */
enum {
  VR_TORQUE = 0,               /* 0..2 */
  VR_ALPHA = 3,                /* 3..5 */
  VR_ALPHA_DOT = 6,            /* 6..8 */
  VR_POSITION = 9,             /* 9..11 */
  VR_LOOP_CLOSURE_ERROR = 12,
  VR_START_POSITION = 13,      /* 13..15 */
  VR_PAYLOAD_MASS = 16,
  VR_COUNT = 17,
};

enum { DIST_NONE = 0, DIST_EQ47, DIST_STEP, DIST_SINUSOID };

/* -- sha256 (FIPS 180-4): the model files are checked against the exporter's digests ------------ */
typedef struct { uint32_t h[8]; uint64_t length; unsigned char block[64]; size_t used; } Sha256;

static const uint32_t SHA_K[64] = {
  0x428a2f98, 0x71374491, 0xb5c0fbcf, 0xe9b5dba5, 0x3956c25b, 0x59f111f1, 0x923f82a4, 0xab1c5ed5,
  0xd807aa98, 0x12835b01, 0x243185be, 0x550c7dc3, 0x72be5d74, 0x80deb1fe, 0x9bdc06a7, 0xc19bf174,
  0xe49b69c1, 0xefbe4786, 0x0fc19dc6, 0x240ca1cc, 0x2de92c6f, 0x4a7484aa, 0x5cb0a9dc, 0x76f988da,
  0x983e5152, 0xa831c66d, 0xb00327c8, 0xbf597fc7, 0xc6e00bf3, 0xd5a79147, 0x06ca6351, 0x14292967,
  0x27b70a85, 0x2e1b2138, 0x4d2c6dfc, 0x53380d13, 0x650a7354, 0x766a0abb, 0x81c2c92e, 0x92722c85,
  0xa2bfe8a1, 0xa81a664b, 0xc24b8b70, 0xc76c51a3, 0xd192e819, 0xd6990624, 0xf40e3585, 0x106aa070,
  0x19a4c116, 0x1e376c08, 0x2748774c, 0x34b0bcb5, 0x391c0cb3, 0x4ed8aa4a, 0x5b9cca4f, 0x682e6ff3,
  0x748f82ee, 0x78a5636f, 0x84c87814, 0x8cc70208, 0x90befffa, 0xa4506ceb, 0xbef9a3f7, 0xc67178f2};

#define ROTR(x, n) (((x) >> (n)) | ((x) << (32 - (n))))

static void sha256_compress(Sha256* s, const unsigned char* p) {
  uint32_t w[64], a, b, c, d, e, f, g, h;
  for (int i = 0; i < 16; i++)
    w[i] = (uint32_t)p[4 * i] << 24 | (uint32_t)p[4 * i + 1] << 16 | (uint32_t)p[4 * i + 2] << 8 | p[4 * i + 3];
  for (int i = 16; i < 64; i++) {
    uint32_t s0 = ROTR(w[i - 15], 7) ^ ROTR(w[i - 15], 18) ^ (w[i - 15] >> 3);
    uint32_t s1 = ROTR(w[i - 2], 17) ^ ROTR(w[i - 2], 19) ^ (w[i - 2] >> 10);
    w[i] = w[i - 16] + s0 + w[i - 7] + s1;
  }
  a = s->h[0]; b = s->h[1]; c = s->h[2]; d = s->h[3]; e = s->h[4]; f = s->h[5]; g = s->h[6]; h = s->h[7];
  for (int i = 0; i < 64; i++) {
    uint32_t t1 = h + (ROTR(e, 6) ^ ROTR(e, 11) ^ ROTR(e, 25)) + ((e & f) ^ (~e & g)) + SHA_K[i] + w[i];
    uint32_t t2 = (ROTR(a, 2) ^ ROTR(a, 13) ^ ROTR(a, 22)) + ((a & b) ^ (a & c) ^ (b & c));
    h = g; g = f; f = e; e = d + t1; d = c; c = b; b = a; a = t1 + t2;
  }
  s->h[0] += a; s->h[1] += b; s->h[2] += c; s->h[3] += d; s->h[4] += e; s->h[5] += f; s->h[6] += g; s->h[7] += h;
}

static void sha256_init(Sha256* s) {
  static const uint32_t h0[8] = {0x6a09e667, 0xbb67ae85, 0x3c6ef372, 0xa54ff53a, 0x510e527f, 0x9b05688c, 0x1f83d9ab, 0x5be0cd19};
  memcpy(s->h, h0, sizeof h0);
  s->length = 0;
  s->used = 0;
}

static void sha256_update(Sha256* s, const unsigned char* data, size_t n) {
  s->length += n;
  while (n > 0) {
    size_t take = 64 - s->used < n ? 64 - s->used : n;
    memcpy(s->block + s->used, data, take);
    s->used += take; data += take; n -= take;
    if (s->used == 64) { sha256_compress(s, s->block); s->used = 0; }
  }
}

static void sha256_hex(Sha256* s, char out[65]) {
  uint64_t bits = s->length * 8;
  unsigned char pad = 0x80, zero = 0, len[8];
  sha256_update(s, &pad, 1);
  while (s->used != 56) sha256_update(s, &zero, 1);
  for (int i = 0; i < 8; i++) len[i] = (unsigned char)(bits >> (56 - 8 * i));
  sha256_update(s, len, 8);
  for (int i = 0; i < 8; i++) snprintf(out + 8 * i, 9, "%08x", s->h[i]);
}

/* sha256 of a file as lowercase hex; 0 if it cannot be read. */
static int sha256_file(const char* path, char out[65]) {
  FILE* f = fopen(path, "rb");
  if (!f) return 0;
  Sha256 s;
  unsigned char buffer[1 << 16];
  size_t n;
  sha256_init(&s);
  while ((n = fread(buffer, 1, sizeof buffer, f)) > 0) sha256_update(&s, buffer, n);
  int ok = !ferror(f);
  fclose(f);
  sha256_hex(&s, out);
  return ok;
}

/* -- what the exporter decided ---------------------------------------------------------------- */
typedef struct {
  char guid[64];
  char model_sha256[65];
  double base_radius_m, platform_radius_m, arm_length_m, forearm_length_m, base_height_m, chain_angles_deg[3];
  double start_position_mm[3];
  double payload_mass_kg, payload_offset_m[3], payload_radius_m, payload_height_m;
  double shoulder_viscous_nms, shoulder_coulomb_nm;
  int disturbance_form;
  double disturbance_amplitude_nm, disturbance_start_s, disturbance_duration_s, disturbance_decay_1_s, disturbance_frequency_rad_s;
  int nfile;
  char file_sha256[MAX_FILES][65];
  char* file_name[MAX_FILES];
} Config;

typedef struct {
  double cos_phi[3], sin_phi[3], dr, la, lb, r, big_r, h;
} Kinematics;

/* -- one instance ------------------------------------------------------------------------------ */
typedef struct {
  fmi2CallbackFunctions cb;
  char* name;
  fmi2Boolean logging_on;
  char* model_dir;          /* resources/model/ */
  Config cfg;
  Kinematics kin;
  /* parameters, fixed after initialisation */
  double start_mm[3], payload_kg, start_time_s;
  int initialised;
  double torque[3];         /* the inputs, held over the next communication step */
  /* the plant, built when the parameters are final */
  mjModel* m;
  mjData* d;
  int plant_error;
  char plant_message[2 * MAX_TEXT];
  int qadr_alpha[3], dof_alpha[3], act[3], qadr_platform, n_loop, nstate;
  long long step;           /* physics steps since the start: time = start_time + step * 1 ms */
  int failed;
  char failure[MAX_TEXT];
  int bad_qacc;             /* MuJoCo's bad-acceleration resets seen so far (a new one is a failure) */
  long long generation, closure_generation;
  double closure_mm;
} Plant;

typedef struct {
  char magic[STATE_MAGIC_SIZE];
  char model_sha256[65];
  double payload_kg, start_time_s;
  int32_t nstate, failed;
  long long step;
  double torque[3];
  int32_t bad_qacc;
  int32_t warning_number[mjNWARNING], warning_lastinfo[mjNWARNING];
  char failure[MAX_TEXT];
  /* followed by nstate doubles of mj_getState(mjSTATE_INTEGRATION) */
} StateHeader;

typedef struct { size_t size; StateHeader* data; } SavedState;

/* -- messages ---------------------------------------------------------------------------------- */
/* A message to the importer's logger: errors always, warnings only with logging on. */
static void say(Plant* p, fmi2Status status, const char* category, const char* format, ...) {
  if (!p || !p->cb.logger) return;
  if (!p->logging_on && status < fmi2Error) return;
  char text[2 * MAX_TEXT], escaped[4 * MAX_TEXT];
  va_list args;
  va_start(args, format);
  vsnprintf(text, sizeof text, format, args);
  va_end(args);
  /* The logger's message is a printf format (FMI 2.0): a '%' must come doubled. */
  size_t j = 0;
  for (size_t i = 0; text[i] && j + 2 < sizeof escaped; i++) {
    escaped[j++] = text[i];
    if (text[i] == '%') escaped[j++] = '%';
  }
  escaped[j] = 0;
  p->cb.logger(p->cb.componentEnvironment, p->name ? p->name : "deltasim_plant", status, category, escaped);
}

#define ERROR_CATEGORY "logStatusError"
#define WARNING_CATEGORY "logStatusWarning"

static char* copy_text(const char* s) {
  size_t n = strlen(s) + 1;
  char* c = malloc(n);
  if (c) memcpy(c, s, n);
  return c;
}

/* -- MuJoCo's warnings: the FMU reports instabilities itself -------------------------------------- */
/* MuJoCo prints warnings to stdout and MUJOCO_LOG.TXT in the working folder unless a handler is
 * set. The handler is process-wide: set ours only where nobody set one (a Python host with
 * mujoco imported may have), and remove it when the last instance goes (the library may be
 * unloaded after that). */
static void quiet_warning(const char* message) { (void)message; }
static int warning_users = 0;
#ifdef _WIN32
static SRWLOCK warning_lock = SRWLOCK_INIT;
#define LOCK() AcquireSRWLockExclusive(&warning_lock)
#define UNLOCK() ReleaseSRWLockExclusive(&warning_lock)
#else
static pthread_mutex_t warning_lock = PTHREAD_MUTEX_INITIALIZER;
#define LOCK() pthread_mutex_lock(&warning_lock)
#define UNLOCK() pthread_mutex_unlock(&warning_lock)
#endif

#ifdef _WIN32
/* Load mujoco.dll from the folder this DLL was loaded from; 0 with `why` set if it cannot be. */
static int load_mujoco(char* why, size_t why_size) {
  HMODULE self = NULL, library;
  wchar_t path[4096];
  LOCK();
  int ok = ds_mj.loaded;
  if (!ok && GetModuleHandleExW(GET_MODULE_HANDLE_EX_FLAG_FROM_ADDRESS | GET_MODULE_HANDLE_EX_FLAG_UNCHANGED_REFCOUNT,
                                (LPCWSTR)(void*)&load_mujoco, &self)) {
    DWORD n = GetModuleFileNameW(self, path, 4096 - 16);
    while (n > 0 && path[n - 1] != L'\\' && path[n - 1] != L'/') n--;
    wcscpy(path + n, L"mujoco.dll");
    library = n > 0 ? LoadLibraryExW(path, NULL, LOAD_WITH_ALTERED_SEARCH_PATH) : NULL;
    if (library) {
      ok = 1;
/* `name` expands to the pointer (ds_mj.name); #name stays the function's name */
#define DS_RESOLVE(name) { FARPROC f = GetProcAddress(library, #name); memcpy(&name, &f, sizeof f); ok = ok && f != NULL; }
      DS_MUJOCO_FUNCTIONS(DS_RESOLVE)
      FARPROC variable = GetProcAddress(library, "mju_user_warning");
      memcpy(&ds_mj.user_warning, &variable, sizeof variable);
      ok = ok && variable != NULL;
      ds_mj.loaded = ok;
      if (!ok) snprintf(why, why_size, "the mujoco.dll beside the FMU's binary lacks a function the slave needs (another MuJoCo version?)");
    } else {
      snprintf(why, why_size, "cannot load mujoco.dll from the FMU's binaries/win64 folder (error %lu)", (unsigned long)GetLastError());
    }
  } else if (!ok) {
    snprintf(why, why_size, "cannot find the FMU's own binary to load mujoco.dll beside it");
  }
  UNLOCK();
  return ok;
}
#endif

static void quiet_warnings_acquire(void) {
  LOCK();
  if (warning_users++ == 0 && mju_user_warning == NULL) mju_user_warning = quiet_warning;
  UNLOCK();
}

static void quiet_warnings_release(void) {
  LOCK();
  if (--warning_users == 0 && mju_user_warning == quiet_warning) mju_user_warning = NULL;
  UNLOCK();
}

/* -- the configuration file --------------------------------------------------------------------- */
static int parse_numbers(const char* text, double* out, int n) {
  char* end;
  for (int i = 0; i < n; i++) {
    out[i] = strtod(text, &end);
    if (end == text) return 0;
    text = end;
  }
  while (isspace((unsigned char)*text)) text++;
  return *text == 0;
}

static void free_config(Config* c) {
  for (int i = 0; i < c->nfile; i++) free(c->file_name[i]);
  c->nfile = 0;
}

/* Read resources/deltasim_plant.cfg; 0 with `why` set when it is missing or malformed. */
static int read_config(const char* path, Config* c, char* why, size_t why_size) {
  FILE* f = fopen(path, "r");
  if (!f) {
    snprintf(why, why_size, "the FMU's resources lack deltasim_plant.cfg (looked for %s): the FMU is damaged; export it again "
             "with 'deltasim export-fmu'", path);
    return 0;
  }
  memset(c, 0, sizeof *c);
  char line[4096];
  int seen_format = 0, lineno = 0, ok = 1;
  unsigned seen = 0;
  while (ok && fgets(line, sizeof line, f)) {
    lineno++;
    size_t n = strlen(line);
    while (n > 0 && (line[n - 1] == '\n' || line[n - 1] == '\r')) line[--n] = 0;
    if (n == 0 || line[0] == '#') continue;
    char* value = strchr(line, ' ');
    if (!value) { ok = 0; break; }
    *value++ = 0;
    const char* key = line;
    if (!strcmp(key, "format")) { seen_format = !strcmp(value, CONFIG_FORMAT); ok = seen_format; }
    else if (!strcmp(key, "guid")) { ok = strlen(value) < sizeof c->guid; if (ok) strcpy(c->guid, value); seen |= 1; }
    else if (!strcmp(key, "model_sha256")) { ok = strlen(value) == 64; if (ok) strcpy(c->model_sha256, value); seen |= 2; }
    else if (!strcmp(key, "geometry")) {
      double g[8];
      ok = parse_numbers(value, g, 8);
      if (ok) {
        c->base_radius_m = g[0]; c->platform_radius_m = g[1]; c->arm_length_m = g[2]; c->forearm_length_m = g[3];
        c->base_height_m = g[4]; c->chain_angles_deg[0] = g[5]; c->chain_angles_deg[1] = g[6]; c->chain_angles_deg[2] = g[7];
      }
      seen |= 4;
    }
    else if (!strcmp(key, "start_position_mm")) { ok = parse_numbers(value, c->start_position_mm, 3); seen |= 8; }
    else if (!strcmp(key, "payload")) {
      double v[6];
      ok = parse_numbers(value, v, 6);
      if (ok) {
        c->payload_mass_kg = v[0]; c->payload_offset_m[0] = v[1]; c->payload_offset_m[1] = v[2]; c->payload_offset_m[2] = v[3];
        c->payload_radius_m = v[4]; c->payload_height_m = v[5];
      }
      seen |= 16;
    }
    else if (!strcmp(key, "friction")) {
      double v[2];
      ok = parse_numbers(value, v, 2);
      if (ok) { c->shoulder_viscous_nms = v[0]; c->shoulder_coulomb_nm = v[1]; }
      seen |= 32;
    }
    else if (!strcmp(key, "disturbance")) {
      char form[16];
      int used = 0;
      double v[5];
      ok = sscanf(value, "%15s %n", form, &used) == 1;
      if (ok) {
        if (!strcmp(form, "none")) c->disturbance_form = DIST_NONE;
        else if (!strcmp(form, "eq47")) c->disturbance_form = DIST_EQ47;
        else if (!strcmp(form, "step")) c->disturbance_form = DIST_STEP;
        else if (!strcmp(form, "sinusoid")) c->disturbance_form = DIST_SINUSOID;
        else ok = 0;
      }
      if (ok && c->disturbance_form != DIST_NONE) {
        ok = parse_numbers(value + used, v, 5);
        c->disturbance_amplitude_nm = v[0]; c->disturbance_start_s = v[1]; c->disturbance_duration_s = v[2];
        c->disturbance_decay_1_s = v[3]; c->disturbance_frequency_rad_s = v[4];
      }
      seen |= 64;
    }
    else if (!strcmp(key, "file")) {
      char* name = strchr(value, ' ');
      ok = name && name - value == 64 && c->nfile < MAX_FILES;
      if (ok) {
        *name++ = 0;
        strcpy(c->file_sha256[c->nfile], value);
        c->file_name[c->nfile] = copy_text(name);
        ok = c->file_name[c->nfile++] != NULL;
      }
    }
    /* other keys: information for people (what was left to the controller, the versions) */
  }
  fclose(f);
  if (!ok || !seen_format || seen != 127) {
    free_config(c);
    snprintf(why, why_size, "%s is not a %s configuration (line %d%s): the FMU is damaged; export it again with 'deltasim export-fmu'",
             path, CONFIG_FORMAT, lineno, seen_format ? "" : ", or an unknown format");
    return 0;
  }
  return 1;
}

/* -- resources location: a file URI (FMI 2.0) ------------------------------------------------------ */
static int hexval(char ch) {
  if (ch >= '0' && ch <= '9') return ch - '0';
  if (ch >= 'a' && ch <= 'f') return ch - 'a' + 10;
  if (ch >= 'A' && ch <= 'F') return ch - 'A' + 10;
  return -1;
}

/* The local path of a file URI (file:///p, file://localhost/p, file:/p) or of a plain path. */
static char* path_of_uri(const char* uri) {
  const char* p = uri;
  if (!strncmp(p, "file://", 7)) {
    p += 7;
    if (!strncmp(p, "localhost/", 10)) p += 9;
  } else if (!strncmp(p, "file:", 5)) {
    p += 5;
  }
#ifdef _WIN32
  if (p[0] == '/' && isalpha((unsigned char)p[1]) && p[2] == ':') p++;  /* file:///C:/... */
#endif
  char* out = malloc(strlen(p) + 2);
  if (!out) return NULL;
  size_t j = 0;
  for (size_t i = 0; p[i]; i++) {
    if (p[i] == '%' && hexval(p[i + 1]) >= 0 && hexval(p[i + 2]) >= 0) {
      out[j++] = (char)(hexval(p[i + 1]) * 16 + hexval(p[i + 2]));
      i += 2;
    } else {
      out[j++] = p[i];
    }
  }
  while (j > 1 && out[j - 1] == '/') j--;
  out[j] = 0;
  return out;
}

static char* join(const char* a, const char* b) {
  size_t n = strlen(a) + strlen(b) + 2;
  char* out = malloc(n);
  if (out) snprintf(out, n, "%s/%s", a, b);
  return out;
}

/* -- kinematics: deltasim/kinematics.py ported (the paper's eq. 1-5, 10) ---------------------------- */
static void kinematics_of(const Config* c, Kinematics* k) {
  for (int i = 0; i < 3; i++) {
    double phi = c->chain_angles_deg[i] * (DS_PI / 180.0);
    k->cos_phi[i] = cos(phi);
    k->sin_phi[i] = sin(phi);
  }
  k->dr = c->base_radius_m - c->platform_radius_m;
  k->la = c->arm_length_m;
  k->lb = c->forearm_length_m;
  k->r = c->platform_radius_m;
  k->big_r = c->base_radius_m;
  k->h = c->base_height_m;
}

/* Python's float modulo (the result has the divisor's sign), as numpy's `%`. */
static double floor_mod(double a, double b) {
  double m = fmod(a, b);
  if (m != 0.0) {
    if ((b < 0) != (m < 0)) m += b;
  } else {
    m = copysign(0.0, b);
  }
  return m;
}

/* Joint angles (rad) of platform position p (m, base frame): DeltaKinematics.inverse(check=False).
 * Returns 0 with a WorkspaceError message when a chain cannot reach p. */
static int inverse_kinematics(const Kinematics* k, const double p[3], double alpha[3], char* why, size_t why_size) {
  double x = p[0], y = p[1], z = p[2];
  if (!(isfinite(x) && isfinite(y) && isfinite(z))) {
    snprintf(why, why_size, "WorkspaceError: position (%.1f, %.1f, %.1f) mm is not finite", x * 1e3, y * 1e3, z * 1e3);
    return 0;
  }
  for (int i = 0; i < 3; i++) {
    double xr = x * k->cos_phi[i] + y * k->sin_phi[i];
    double yt = -x * k->sin_phi[i] + y * k->cos_phi[i];
    double big_x = xr - k->dr;
    double kk = (big_x * big_x + yt * yt + z * z + k->la * k->la - k->lb * k->lb) / (2.0 * k->la);
    double ratio = kk / hypot(big_x, z);
    if (fabs(ratio) > 1.0 || isnan(ratio)) {
      double norm = sqrt(x * x + y * y + z * z);
      const char* reason = (ratio > 0 || norm > k->lb) ? "too far from the shoulder: the forearm cannot stretch to it"
                                                        : "too close to the shoulder: arm and forearm cannot fold onto it";
      snprintf(why, why_size, "WorkspaceError: point (%.1f, %.1f, %.1f) mm is outside the workspace: chain %d cannot reach it (%s)",
               x * 1e3, y * 1e3, z * 1e3, i + 1, reason);
      return 0;
    }
    double a = atan2(z, big_x) - acos(ratio);
    alpha[i] = floor_mod(a + DS_PI, 2 * DS_PI) - DS_PI;
  }
  return 1;
}

/* Unit quaternion (w, x, y, z) of the smallest rotation taking +z onto `direction`. */
static void quat_from_z(const double direction[3], double q[4]) {
  double n = sqrt(direction[0] * direction[0] + direction[1] * direction[1] + direction[2] * direction[2]);
  double d[3] = {direction[0] / n, direction[1] / n, direction[2] / n};
  double w = 1.0 + d[2];
  if (w < 1e-12) { q[0] = 0; q[1] = 1; q[2] = 0; q[3] = 0; return; }
  double v[4] = {w, -d[1], d[0], 0.0};
  double vn = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2] + v[3] * v[3]);
  for (int i = 0; i < 4; i++) q[i] = v[i] / vn;
}

/* Every joint of the mechanism with all six loops closed at p (m, base frame), in the order of
 * deltasim.kinematics.closed_chain_qpos: per chain α, rod a's and rod b's quaternions; then the
 * platform's free joint (MuJoCo world position, the base frame's orientation). */
static int closed_chain(const Kinematics* k, const double p[3], double out[CLOSED_CHAIN_NQ], char* why, size_t why_size) {
  double alpha[3];
  if (!inverse_kinematics(k, p, alpha, why, why_size)) return 0;
  for (int i = 0; i < 3; i++) {
    double u[3] = {k->cos_phi[i], k->sin_phi[i], 0.0}, t[3] = {-k->sin_phi[i], k->cos_phi[i], 0.0};
    double zc[3] = {u[1] * t[2] - u[2] * t[1], u[2] * t[0] - u[0] * t[2], u[0] * t[1] - u[1] * t[0]};
    double ca = cos(alpha[i]), sa = sin(alpha[i]), x_arm[3], z_arm[3], rod[3], local[3], q[4];
    for (int j = 0; j < 3; j++) {
      x_arm[j] = ca * u[j] + sa * zc[j];
      z_arm[j] = -sa * u[j] + ca * zc[j];
    }
    for (int j = 0; j < 3; j++) rod[j] = p[j] + k->r * u[j] - (k->big_r * u[j] + k->la * x_arm[j]);
    local[0] = x_arm[0] * rod[0] + x_arm[1] * rod[1] + x_arm[2] * rod[2];
    local[1] = t[0] * rod[0] + t[1] * rod[1] + t[2] * rod[2];
    local[2] = z_arm[0] * rod[0] + z_arm[1] * rod[1] + z_arm[2] * rod[2];
    quat_from_z(local, q);
    double* chain = out + 9 * i;
    chain[0] = alpha[i];
    memcpy(chain + 1, q, sizeof q);
    memcpy(chain + 5, q, sizeof q);
  }
  out[27] = p[0]; out[28] = -p[1]; out[29] = k->h - p[2];
  out[30] = 0.0; out[31] = 1.0; out[32] = 0.0; out[33] = 0.0;
  return 1;
}

/* For the tests: the start configuration of a geometry (R, r, L_a, L_b, base height (m), φ1..3
 * (deg)) at p (m), as deltasim.kinematics.closed_chain_qpos gives it. 1 on success, else 0 and
 * the reason in `why`. */
DS_EXPORT int deltasim_closed_chain_qpos(const double geometry[8], const double p[3], double qpos[CLOSED_CHAIN_NQ], char* why,
                                         int why_size) {
  Config c;
  Kinematics k;
  memset(&c, 0, sizeof c);
  c.base_radius_m = geometry[0]; c.platform_radius_m = geometry[1]; c.arm_length_m = geometry[2];
  c.forearm_length_m = geometry[3]; c.base_height_m = geometry[4];
  for (int i = 0; i < 3; i++) c.chain_angles_deg[i] = geometry[5 + i];
  kinematics_of(&c, &k);
  return closed_chain(&k, p, qpos, why, (size_t)why_size);
}

/* -- the plant ------------------------------------------------------------------------------------- */
static void free_plant(Plant* p) {
  if (p->d) mj_deleteData(p->d);
  if (p->m) mj_deleteModel(p->m);
  p->d = NULL;
  p->m = NULL;
  p->plant_error = 0;
  p->plant_message[0] = 0;
}

static int plant_fails(Plant* p, const char* format, ...) {
  va_list args;
  char text[MAX_TEXT];
  va_start(args, format);
  vsnprintf(text, sizeof text, format, args);
  va_end(args);
  snprintf(p->plant_message, sizeof p->plant_message, "cannot start the plant: %s", text);
  if (p->d) mj_deleteData(p->d);
  if (p->m) mj_deleteModel(p->m);
  p->d = NULL;
  p->m = NULL;
  p->plant_error = 1;
  say(p, fmi2Error, ERROR_CATEGORY, "%s", p->plant_message);
  return 0;
}

/* A solid cylinder of `mass` welded under the platform, its centre of mass moved by the exported
 * offset: deltasim.plant._add_payload. */
static int add_payload(Plant* p, mjSpec* spec, char* why, size_t why_size) {
  const Config* c = &p->cfg;
  mjsBody* platform = mjs_findBody(spec, "platform");
  mjsElement* mount_element = mjs_findElement(spec, mjOBJ_SITE, "payload_mount");
  mjsSite* mount = mount_element ? mjs_asSite(mount_element) : NULL;
  if (!platform || !mount) {
    snprintf(why, why_size, "the model has no body 'platform' or site 'payload_mount' to hang the payload from");
    return 0;
  }
  double mount_z = mount->pos[2], r = c->payload_radius_m, h = c->payload_height_m, mass = p->payload_kg;
  mjsBody* body = mjs_addBody(platform, NULL);
  mjs_setName(body->element, "payload");
  body->pos[0] = c->payload_offset_m[0];
  body->pos[1] = c->payload_offset_m[1];
  body->pos[2] = mount_z + h / 2 + c->payload_offset_m[2];
  body->mass = mass;
  body->inertia[0] = mass * (3 * r * r + h * h) / 12;
  body->inertia[1] = mass * (3 * r * r + h * h) / 12;
  body->inertia[2] = mass * r * r / 2;
  body->explicitinertial = 1;
  mjsGeom* geom = mjs_addGeom(body, NULL);
  mjs_setName(geom->element, "payload");
  geom->type = mjGEOM_CYLINDER;
  geom->size[0] = r; geom->size[1] = h / 2; geom->size[2] = 0;
  geom->contype = 0;
  geom->conaffinity = 0;
  geom->density = 0;
  geom->group = 2;
  geom->rgba[0] = 0.8f; geom->rgba[1] = 0.45f; geom->rgba[2] = 0.1f; geom->rgba[3] = 1.0f;
  return 1;
}

static int find_id(const mjModel* m, int type, const char* name, int* id, char* missing, size_t missing_size) {
  *id = mj_name2id(m, type, name);
  if (*id < 0) snprintf(missing, missing_size, "the model has no %s '%s'", type == mjOBJ_JOINT ? "joint" : "actuator", name);
  return *id >= 0;
}

/* Build the plant for the current parameters (deltasim.simulate.plant_for + DeltaPlant.reset). */
static int build_plant(Plant* p) {
  if (p->m) return 1;
  if (p->plant_error) return 0;
  char why[MAX_TEXT] = "";
  if (!(isfinite(p->payload_kg) && p->payload_kg >= 0))
    return plant_fails(p, "ConfigError: payload_mass must be >= 0 kg, got %.17g", p->payload_kg);
  for (int i = 0; i < 3; i++)
    if (!isfinite(p->start_mm[i]))
      return plant_fails(p, "ConfigError: start_position must be three finite numbers (mm), got (%g, %g, %g)",
                         p->start_mm[0], p->start_mm[1], p->start_mm[2]);
  char* scene = join(p->model_dir, "scene.xml");
  if (!scene) return plant_fails(p, "out of memory");
  if (p->payload_kg > 0) {
    mjSpec* spec = mj_parseXML(scene, NULL, why, sizeof why);
    if (spec && add_payload(p, spec, why, sizeof why)) {
      p->m = mj_compile(spec, NULL);
      if (!p->m) snprintf(why, sizeof why, "%s", mjs_getError(spec));
    }
    if (spec) mj_deleteSpec(spec);
  } else {
    p->m = mj_loadXML(scene, NULL, why, sizeof why);
  }
  free(scene);
  if (!p->m) return plant_fails(p, "MuJoCo cannot load the model: %s", why);
  mjModel* m = p->m;
  if (fabs(m->opt.timestep - PHYSICS_STEP_S) > 1e-12)
    return plant_fails(p, "ConfigError: the model's time step is %g s; the FMU steps MuJoCo at %g s", m->opt.timestep, PHYSICS_STEP_S);
  static const char* chain_joint[3][3] = {{"shoulder1", "rod1a_ball", "rod1b_ball"},
                                          {"shoulder2", "rod2a_ball", "rod2b_ball"},
                                          {"shoulder3", "rod3a_ball", "rod3b_ball"}};
  static const char* motor[3] = {"motor1", "motor2", "motor3"};
  int qadr[3][3], platform;
  for (int i = 0; i < 3; i++) {
    for (int j = 0; j < 3; j++) {
      int id;
      if (!find_id(m, mjOBJ_JOINT, chain_joint[i][j], &id, why, sizeof why)) return plant_fails(p, "%s", why);
      qadr[i][j] = m->jnt_qposadr[id];
      if (j == 0) { p->qadr_alpha[i] = m->jnt_qposadr[id]; p->dof_alpha[i] = m->jnt_dofadr[id]; }
    }
    if (!find_id(m, mjOBJ_ACTUATOR, motor[i], &p->act[i], why, sizeof why)) return plant_fails(p, "%s", why);
  }
  if (!find_id(m, mjOBJ_JOINT, "platform", &platform, why, sizeof why)) return plant_fails(p, "%s", why);
  p->qadr_platform = m->jnt_qposadr[platform];
  for (int i = 0; i < 3; i++) {  /* shoulder friction: a plant effect added to the model's own */
    m->dof_damping[p->dof_alpha[i]] += p->cfg.shoulder_viscous_nms;
    m->dof_frictionloss[p->dof_alpha[i]] += p->cfg.shoulder_coulomb_nm;
  }
  p->d = mj_makeData(m);
  if (!p->d) return plant_fails(p, "MuJoCo cannot allocate its data");
  double start_m[3] = {p->start_mm[0] / 1e3, p->start_mm[1] / 1e3, p->start_mm[2] / 1e3}, q[CLOSED_CHAIN_NQ];
  if (!closed_chain(&p->kin, start_m, q, why, sizeof why)) return plant_fails(p, "%s", why);
  mj_resetData(m, p->d);
  for (int i = 0; i < 3; i++) {
    p->d->qpos[qadr[i][0]] = q[9 * i];
    memcpy(p->d->qpos + qadr[i][1], q + 9 * i + 1, 4 * sizeof(double));
    memcpy(p->d->qpos + qadr[i][2], q + 9 * i + 5, 4 * sizeof(double));
  }
  memcpy(p->d->qpos + p->qadr_platform, q + 27, 7 * sizeof(double));
  mj_forward(m, p->d);
  p->n_loop = 3 * m->neq;
  for (int i = 0; i < p->n_loop; i++)  /* the loops' rows come first: the envelope reads them there */
    if (i >= p->d->nefc || p->d->efc_type[i] != mjCNSTR_EQUALITY)
      return plant_fails(p, "the model's first %d constraint rows are not its loops' (a model deltasim did not generate?)", p->n_loop);
  p->nstate = mj_stateSize(m, mjSTATE_INTEGRATION);
  p->step = 0;
  p->failed = 0;
  p->failure[0] = 0;
  p->bad_qacc = p->d->warning[mjWARN_BADQACC].number;
  p->generation++;
  return 1;
}

static double time_of(const Plant* p, long long step) { return p->start_time_s + (double)step * PHYSICS_STEP_S; }

/* The scenario's disturbance at time t (N.m, the same on every joint): TorqueDisturbance.torque_nm. */
static double disturbance_at(const Config* c, double t) {
  if (c->disturbance_form == DIST_NONE) return 0.0;
  if (!(t >= c->disturbance_start_s - 1e-12 && t < c->disturbance_start_s + c->disturbance_duration_s - 1e-12)) return 0.0;
  switch (c->disturbance_form) {
    case DIST_EQ47: return c->disturbance_amplitude_nm * exp(-c->disturbance_decay_1_s * t) * sin(c->disturbance_frequency_rad_s * t);
    case DIST_STEP: return c->disturbance_amplitude_nm;
    default: return c->disturbance_amplitude_nm * sin(c->disturbance_frequency_rad_s * (t - c->disturbance_start_s));
  }
}

static double loop_closure_mm(const Plant* p) {
  const mjtNum* v = p->d->efc_pos;
  double largest = 0.0;
  for (int i = 0; i < p->n_loop; i += 3) {
    double s = v[i] * v[i] + v[i + 1] * v[i + 1] + v[i + 2] * v[i + 2];
    if (!(s <= largest)) largest = s;  /* NaN wins, as numpy's max */
  }
  return sqrt(largest) * 1e3;
}

/* Why the communication step [t, t + h) cannot be taken now (NULL if it can). */
static const char* refusal(Plant* p, double t, double h, char* why, size_t why_size) {
  if (p->failed) {
    snprintf(why, why_size, "the FMU stopped at an earlier error and takes no more steps until a saved state is restored: %s", p->failure);
    return why;
  }
  if (!(isfinite(h) && h > 0)) {
    snprintf(why, why_size, "communication step size %.17g s: it must be a positive whole multiple of the 1 ms physics step", h);
    return why;
  }
  double steps = h / PHYSICS_STEP_S, n = nearbyint(steps);
  if (n < 1 || fabs(steps - n) > STEP_TOLERANCE * (n > 1 ? n : 1)) {
    snprintf(why, why_size, "communication step size %.9g ms is not a whole multiple of the 1 ms physics step MuJoCo runs at inside "
             "the FMU (use 1 ms, 2 ms, 5 ms...)", h * 1e3);
    return why;
  }
  double now = time_of(p, p->step), scale = fabs(t) > 1.0 ? fabs(t) : 1.0;
  if (!(isfinite(t) && fabs(t - now) <= STEP_TOLERANCE * PHYSICS_STEP_S * scale)) {
    snprintf(why, why_size, "communication point t = %.17g s differs from the FMU's time %.17g s (a master steps an FMU from where it "
             "is, or restores a saved state first)", t, now);
    return why;
  }
  const double* tau = p->torque;
  if (!(fabs(tau[0]) <= TORQUE_LIMIT_NM && fabs(tau[1]) <= TORQUE_LIMIT_NM && fabs(tau[2]) <= TORQUE_LIMIT_NM)) {
    if (!(isfinite(tau[0]) && isfinite(tau[1]) && isfinite(tau[2])))
      snprintf(why, why_size, "torque inputs [%g, %g, %g] N·m are not finite at t = %.3f s", tau[0], tau[1], tau[2], t);
    else
      snprintf(why, why_size, "torque inputs [%g, %g, %g] N·m exceed ±%g N·m at t = %.3f s (deltasim's runaway-torque limit)",
               tau[0], tau[1], tau[2], TORQUE_LIMIT_NM, t);
    return why;
  }
  return NULL;
}

static void fail(Plant* p, const char* format, ...) {
  va_list args;
  va_start(args, format);
  vsnprintf(p->failure, sizeof p->failure, format, args);
  va_end(args);
  p->failed = 1;
}

/* Take n physics steps with the held torque (FmuPlant.advance); 0 on a failure (p->failure). */
static int advance(Plant* p, long long n) {
  mjModel* m = p->m;
  mjData* d = p->d;
  const double limit2 = LOOP_CLOSURE_LIMIT_M * LOOP_CLOSURE_LIMIT_M;
  p->generation++;
  for (long long i = 0; i < n; i++) {
    long long k = p->step;
    double alpha_before[3] = {d->qpos[p->qadr_alpha[0]], d->qpos[p->qadr_alpha[1]], d->qpos[p->qadr_alpha[2]]};
    double extra = disturbance_at(&p->cfg, time_of(p, k));
    for (int j = 0; j < 3; j++) d->ctrl[p->act[j]] = p->torque[j] + extra;
    mj_step(m, d);
    p->step = k + 1;
    const mjtNum* v = d->efc_pos;  /* the loops' rows, for the state the step started from */
    double squared = 0.0;
    for (int j = 0; j < p->n_loop; j++) squared += v[j] * v[j];
    int reset = d->warning[mjWARN_BADQACC].number > p->bad_qacc;
    if (!(squared <= limit2) || reset) {
      double closure = loop_closure_mm(p), t = time_of(p, k);
      /* deltasim.simulate.first_failure: the earliest of its messages (they sort by text here) */
      if (!(closure <= LOOP_CLOSURE_LIMIT_M * 1e3)) {
        fail(p, "physics diverged at t = %.3f s: loop-closure error %.3g mm exceeds %g mm", t, closure, LOOP_CLOSURE_LIMIT_M * 1e3);
        return 0;
      }
      if (!(isfinite(alpha_before[0]) && isfinite(alpha_before[1]) && isfinite(alpha_before[2]))) {
        fail(p, "state became NaN at t = %.3f s", t);
        return 0;
      }
      if (reset) {
        fail(p, "MuJoCo reset the simulation (bad acceleration) near t = %.3f s", t);
        return 0;
      }
    }
  }
  double s = 0.0;
  for (int j = 0; j < 3; j++) s += d->qpos[p->qadr_alpha[j]] * d->qpos[p->qadr_alpha[j]] + d->qvel[p->dof_alpha[j]] * d->qvel[p->dof_alpha[j]];
  if (!isfinite(s)) {
    fail(p, "state became NaN at t = %.3f s", time_of(p, p->step));
    return 0;
  }
  return 1;
}

static double output(Plant* p, fmi2ValueReference vr) {
  if (vr < VR_START_POSITION && vr >= VR_ALPHA && !build_plant(p)) return NAN;
  const mjData* d = p->d;
  if (vr >= VR_ALPHA && vr < VR_ALPHA + 3) return d->qpos[p->qadr_alpha[vr - VR_ALPHA]];
  if (vr >= VR_ALPHA_DOT && vr < VR_ALPHA_DOT + 3) return d->qvel[p->dof_alpha[vr - VR_ALPHA_DOT]];
  if (vr == VR_POSITION) return d->qpos[p->qadr_platform] * 1e3;  /* MuJoCo's world -> the base frame (mm) */
  if (vr == VR_POSITION + 1) return -d->qpos[p->qadr_platform + 1] * 1e3;
  if (vr == VR_POSITION + 2) return (p->cfg.base_height_m - d->qpos[p->qadr_platform + 2]) * 1e3;
  if (vr == VR_LOOP_CLOSURE_ERROR) {
    /* MuJoCo's position stage for the current state, on demand: nothing the next step computes
     * depends on it (mj_step starts with the same stage). */
    if (p->closure_generation != p->generation) {
      mj_fwdPosition(p->m, p->d);
      p->closure_mm = loop_closure_mm(p);
      p->closure_generation = p->generation;
    }
    return p->closure_mm;
  }
  return NAN;
}

/* -- FMI 2.0: common functions ------------------------------------------------------------------- */
const char* fmi2GetTypesPlatform(void) { return fmi2TypesPlatform; }
const char* fmi2GetVersion(void) { return fmi2Version; }

fmi2Status fmi2SetDebugLogging(fmi2Component c, fmi2Boolean loggingOn, size_t nCategories, const fmi2String categories[]) {
  (void)nCategories;
  (void)categories;
  if (!c) return fmi2Error;
  ((Plant*)c)->logging_on = loggingOn;
  return fmi2OK;
}

static void set_defaults(Plant* p) {
  for (int i = 0; i < 3; i++) p->start_mm[i] = p->cfg.start_position_mm[i];
  p->payload_kg = p->cfg.payload_mass_kg;
  p->start_time_s = 0.0;
  p->initialised = 0;
  p->torque[0] = p->torque[1] = p->torque[2] = 0.0;
  p->step = 0;
  p->failed = 0;
  p->failure[0] = 0;
}

static void free_instance(Plant* p) {
  free_plant(p);
  free_config(&p->cfg);
  free(p->model_dir);
  free(p->name);
  free(p);
}

fmi2Component fmi2Instantiate(fmi2String instanceName, fmi2Type fmuType, fmi2String fmuGUID, fmi2String fmuResourceLocation,
                              const fmi2CallbackFunctions* functions, fmi2Boolean visible, fmi2Boolean loggingOn) {
  (void)visible;
  if (!functions || !functions->logger) return NULL;
  Plant* p = calloc(1, sizeof *p);
  if (!p) return NULL;
  p->cb = *functions;
  p->logging_on = loggingOn;
  p->name = copy_text(instanceName ? instanceName : "deltasim_plant");
  char why[2 * MAX_TEXT];
  if (fmuType != fmi2CoSimulation) {
    say(p, fmi2Fatal, ERROR_CATEGORY, "deltasim_plant is a co-simulation FMU; it cannot be instantiated for model exchange");
    free_instance(p);
    return NULL;
  }
  if (!fmuResourceLocation || !*fmuResourceLocation) {
    say(p, fmi2Fatal, ERROR_CATEGORY, "fmi2Instantiate needs the FMU's resource location (its resources/ folder)");
    free_instance(p);
    return NULL;
  }
  char* resources = path_of_uri(fmuResourceLocation);
  char* cfg_path = resources ? join(resources, "deltasim_plant.cfg") : NULL;
  p->model_dir = resources ? join(resources, "model") : NULL;
  int ok = cfg_path && p->model_dir && read_config(cfg_path, &p->cfg, why, sizeof why);
  if (!cfg_path || !p->model_dir) snprintf(why, sizeof why, "out of memory");
  free(cfg_path);
  if (ok && fmuGUID && strcmp(fmuGUID, p->cfg.guid) != 0) {
    snprintf(why, sizeof why, "the GUID %s given to fmi2Instantiate is not this FMU's (%s): the model description and the resources "
             "come from different exports", fmuGUID, p->cfg.guid);
    ok = 0;
  }
  for (int i = 0; ok && i < p->cfg.nfile; i++) {
    char digest[65];
    char* file = join(p->model_dir, p->cfg.file_name[i]);
    if (!file || !sha256_file(file, digest)) {
      snprintf(why, sizeof why, "the FMU's resource model/%s is missing (looked in %s): the FMU is damaged; export it again with "
               "'deltasim export-fmu'", p->cfg.file_name[i], p->model_dir);
      ok = 0;
    } else if (strcmp(digest, p->cfg.file_sha256[i]) != 0) {
      snprintf(why, sizeof why, "the FMU's resource model/%s differs from the exported one (sha256 mismatch): the FMU was altered; "
               "export it again with 'deltasim export-fmu'", p->cfg.file_name[i]);
      ok = 0;
    }
    free(file);
  }
  free(resources);
  if (!ok) {
    say(p, fmi2Fatal, ERROR_CATEGORY, "%s", why);
    free_instance(p);
    return NULL;
  }
#ifdef _WIN32
  if (!load_mujoco(why, sizeof why)) {
    say(p, fmi2Fatal, ERROR_CATEGORY, "%s", why);
    free_instance(p);
    return NULL;
  }
#endif
  kinematics_of(&p->cfg, &p->kin);
  set_defaults(p);
  quiet_warnings_acquire();
  return p;
}

void fmi2FreeInstance(fmi2Component c) {
  if (!c) return;
  free_instance((Plant*)c);
  quiet_warnings_release();
}

fmi2Status fmi2SetupExperiment(fmi2Component c, fmi2Boolean toleranceDefined, fmi2Real tolerance, fmi2Real startTime,
                               fmi2Boolean stopTimeDefined, fmi2Real stopTime) {
  (void)toleranceDefined; (void)tolerance; (void)stopTimeDefined; (void)stopTime;
  Plant* p = c;
  if (!p) return fmi2Error;
  if (p->initialised) {
    say(p, fmi2Warning, WARNING_CATEGORY, "fmi2SetupExperiment after initialisation: ignored");
    return fmi2Warning;
  }
  if (!isfinite(startTime)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2SetupExperiment: start time %g is not finite", startTime);
    return fmi2Error;
  }
  p->start_time_s = startTime;
  p->step = 0;
  return fmi2OK;
}

fmi2Status fmi2EnterInitializationMode(fmi2Component c) { return c ? fmi2OK : fmi2Error; }

fmi2Status fmi2ExitInitializationMode(fmi2Component c) {
  Plant* p = c;
  if (!p) return fmi2Error;
  p->initialised = 1;
  build_plant(p);  /* an error is reported now and again at the first fmi2DoStep */
  return fmi2OK;
}

fmi2Status fmi2Terminate(fmi2Component c) { return c ? fmi2OK : fmi2Error; }

fmi2Status fmi2Reset(fmi2Component c) {
  Plant* p = c;
  if (!p) return fmi2Error;
  free_plant(p);
  set_defaults(p);
  return fmi2OK;
}

/* -- variables ----------------------------------------------------------------------------------- */
fmi2Status fmi2GetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Real value[]) {
  Plant* p = c;
  if (!p) return fmi2Error;
  if (p->m) {  /* the hot path: the joint state, every communication step */
    const mjData* d = p->d;
    size_t i = 0;
    for (; i < nvr; i++) {
      fmi2ValueReference r = vr[i];
      if (r >= VR_ALPHA && r < VR_ALPHA + 3) value[i] = d->qpos[p->qadr_alpha[r - VR_ALPHA]];
      else if (r >= VR_ALPHA_DOT && r < VR_ALPHA_DOT + 3) value[i] = d->qvel[p->dof_alpha[r - VR_ALPHA_DOT]];
      else break;
    }
    if (i == nvr) return fmi2OK;
  }
  for (size_t i = 0; i < nvr; i++) {
    fmi2ValueReference r = vr[i];
    if (r < VR_ALPHA) value[i] = p->torque[r];
    else if (r < VR_START_POSITION) value[i] = output(p, r);
    else if (r < VR_START_POSITION + 3) value[i] = p->start_mm[r - VR_START_POSITION];
    else if (r == VR_PAYLOAD_MASS) value[i] = p->payload_kg;
    else {
      say(p, fmi2Error, ERROR_CATEGORY, "fmi2GetReal: value reference %u is not a Real of this FMU", r);
      return fmi2Error;
    }
  }
  return fmi2OK;
}

fmi2Status fmi2SetReal(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Real value[]) {
  static const char* parameter_name[4] = {"start_position[1]", "start_position[2]", "start_position[3]", "payload_mass"};
  Plant* p = c;
  if (!p) return fmi2Error;
  fmi2Status status = fmi2OK;
  for (size_t i = 0; i < nvr; i++) {
    fmi2ValueReference r = vr[i];
    if (r < VR_ALPHA) {
      p->torque[r] = value[i];
    } else if (r >= VR_START_POSITION && r <= VR_PAYLOAD_MASS) {
      double* slot = r == VR_PAYLOAD_MASS ? &p->payload_kg : &p->start_mm[r - VR_START_POSITION];
      if (p->initialised) {
        if (value[i] != *slot) {
          say(p, fmi2Warning, WARNING_CATEGORY, "%s is a fixed parameter: it can be set only before initialisation ends; %.17g ignored",
              parameter_name[r - VR_START_POSITION], value[i]);
          status = status > fmi2Warning ? status : fmi2Warning;
        }
      } else if (value[i] != *slot || isnan(value[i])) {
        *slot = value[i];
        free_plant(p);  /* built again, from the final parameters, when needed */
      }
    } else if (r < VR_COUNT) {
      say(p, fmi2Error, ERROR_CATEGORY, "fmi2SetReal: value reference %u is an output; it cannot be set", r);
      return fmi2Error;
    } else {
      say(p, fmi2Error, ERROR_CATEGORY, "fmi2SetReal: value reference %u is not a Real of this FMU", r);
      return fmi2Error;
    }
  }
  return status;
}

static fmi2Status no_variables(Plant* p, const char* function, size_t nvr) {
  if (nvr == 0) return fmi2OK;
  say(p, fmi2Error, ERROR_CATEGORY, "%s: this FMU has only Real variables", function);
  return fmi2Error;
}

fmi2Status fmi2GetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Integer value[]) {
  (void)vr; (void)value;
  return no_variables(c, "fmi2GetInteger", nvr);
}
fmi2Status fmi2GetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2Boolean value[]) {
  (void)vr; (void)value;
  return no_variables(c, "fmi2GetBoolean", nvr);
}
fmi2Status fmi2GetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, fmi2String value[]) {
  (void)vr; (void)value;
  return no_variables(c, "fmi2GetString", nvr);
}
fmi2Status fmi2SetInteger(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer value[]) {
  (void)vr; (void)value;
  return no_variables(c, "fmi2SetInteger", nvr);
}
fmi2Status fmi2SetBoolean(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Boolean value[]) {
  (void)vr; (void)value;
  return no_variables(c, "fmi2SetBoolean", nvr);
}
fmi2Status fmi2SetString(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2String value[]) {
  (void)vr; (void)value;
  return no_variables(c, "fmi2SetString", nvr);
}

/* -- state ---------------------------------------------------------------------------------------- */
static size_t state_size(const Plant* p) { return sizeof(StateHeader) + (size_t)p->nstate * sizeof(double); }

static void save_into(Plant* p, SavedState* s) {
  StateHeader* h = s->data;
  memset(h, 0, sizeof *h);
  memcpy(h->magic, STATE_MAGIC, sizeof STATE_MAGIC);
  memcpy(h->model_sha256, p->cfg.model_sha256, 65);
  h->payload_kg = p->payload_kg;
  h->start_time_s = p->start_time_s;
  h->nstate = p->nstate;
  h->failed = p->failed;
  h->step = p->step;
  memcpy(h->torque, p->torque, sizeof h->torque);
  h->bad_qacc = p->bad_qacc;
  for (int i = 0; i < mjNWARNING; i++) {
    h->warning_number[i] = p->d->warning[i].number;
    h->warning_lastinfo[i] = p->d->warning[i].lastinfo;
  }
  memcpy(h->failure, p->failure, sizeof h->failure);
  mj_getState(p->m, p->d, (mjtNum*)(h + 1), mjSTATE_INTEGRATION);
}

fmi2Status fmi2GetFMUstate(fmi2Component c, fmi2FMUstate* FMUstate) {
  Plant* p = c;
  if (!p || !FMUstate) return fmi2Error;
  if (!build_plant(p)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2GetFMUstate: no plant to save: %s", p->plant_message);
    return fmi2Error;
  }
  SavedState* s = *FMUstate;
  size_t size = state_size(p);
  if (s && s->size != size) {
    free(s->data);
    s->data = NULL;
  }
  if (!s) {
    s = calloc(1, sizeof *s);
    if (!s) return fmi2Error;
  }
  if (!s->data) {
    s->data = malloc(size);
    s->size = size;
    if (!s->data) {
      free(s);
      *FMUstate = NULL;
      return fmi2Error;
    }
  }
  save_into(p, s);
  *FMUstate = s;
  return fmi2OK;
}

/* Why a state's bytes cannot be restored into this instance (NULL if they can). */
static const char* state_refusal(const Plant* p, const StateHeader* h, size_t size, char* why, size_t why_size) {
  if (size < sizeof *h || memcmp(h->magic, STATE_MAGIC, sizeof STATE_MAGIC) != 0) {
    snprintf(why, why_size, "the %zu bytes given are not a state of this FMU (no %s header)", size, STATE_MAGIC);
    return why;
  }
  if (memcmp(h->model_sha256, p->cfg.model_sha256, 65) != 0) {
    snprintf(why, why_size, "the state is of another FMU (another robot model)");
    return why;
  }
  if (h->payload_kg != p->payload_kg || h->start_time_s != p->start_time_s) {
    snprintf(why, why_size, "the state is of an instance with payload_mass %.17g kg and start time %.17g s; this one has %.17g kg, %.17g s",
             h->payload_kg, h->start_time_s, p->payload_kg, p->start_time_s);
    return why;
  }
  if (h->nstate != p->nstate || size != state_size(p)) {
    snprintf(why, why_size, "the state's %zu bytes do not fit this FMU's state of %zu (a damaged or truncated state)", size, state_size(p));
    return why;
  }
  return NULL;
}

fmi2Status fmi2SetFMUstate(fmi2Component c, fmi2FMUstate FMUstate) {
  Plant* p = c;
  char why[MAX_TEXT];
  if (!p) return fmi2Error;
  SavedState* s = FMUstate;
  if (!s || !s->data) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2SetFMUstate: no state given");
    return fmi2Error;
  }
  if (!build_plant(p)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2SetFMUstate: no plant to restore: %s", p->plant_message);
    return fmi2Error;
  }
  if (state_refusal(p, s->data, s->size, why, sizeof why)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2SetFMUstate: %s; the state is kept", why);
    return fmi2Error;
  }
  const StateHeader* h = s->data;
  mj_setState(p->m, p->d, (const mjtNum*)(h + 1), mjSTATE_INTEGRATION);
  for (int i = 0; i < mjNWARNING; i++) {
    p->d->warning[i].number = h->warning_number[i];
    p->d->warning[i].lastinfo = h->warning_lastinfo[i];
  }
  p->step = h->step;
  p->failed = h->failed;
  memcpy(p->failure, h->failure, sizeof p->failure);
  p->failure[sizeof p->failure - 1] = 0;
  memcpy(p->torque, h->torque, sizeof p->torque);
  p->bad_qacc = h->bad_qacc;
  p->generation++;
  return fmi2OK;
}

fmi2Status fmi2FreeFMUstate(fmi2Component c, fmi2FMUstate* FMUstate) {
  (void)c;
  if (!FMUstate || !*FMUstate) return fmi2OK;
  SavedState* s = *FMUstate;
  free(s->data);
  free(s);
  *FMUstate = NULL;
  return fmi2OK;
}

fmi2Status fmi2SerializedFMUstateSize(fmi2Component c, fmi2FMUstate FMUstate, size_t* size) {
  (void)c;
  SavedState* s = FMUstate;
  if (!s || !size) return fmi2Error;
  *size = s->size;
  return fmi2OK;
}

fmi2Status fmi2SerializeFMUstate(fmi2Component c, fmi2FMUstate FMUstate, fmi2Byte serializedState[], size_t size) {
  Plant* p = c;
  SavedState* s = FMUstate;
  if (!s || !serializedState || size < s->size) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2SerializeFMUstate: a buffer of %zu bytes cannot hold the state's %zu", size, s ? s->size : 0);
    return fmi2Error;
  }
  memcpy(serializedState, s->data, s->size);
  return fmi2OK;
}

fmi2Status fmi2DeSerializeFMUstate(fmi2Component c, const fmi2Byte serializedState[], size_t size, fmi2FMUstate* FMUstate) {
  Plant* p = c;
  char why[MAX_TEXT];
  if (!p || !FMUstate) return fmi2Error;
  if (!build_plant(p)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2DeSerializeFMUstate: no plant: %s", p->plant_message);
    return fmi2Error;
  }
  StateHeader header;
  memset(&header, 0, sizeof header);
  if (serializedState) memcpy(&header, serializedState, size < sizeof header ? size : sizeof header);
  if (!serializedState || state_refusal(p, &header, size, why, sizeof why)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2DeSerializeFMUstate: %s", serializedState ? why : "no bytes given");
    return fmi2Error;
  }
  SavedState* s = calloc(1, sizeof *s);
  if (!s || !(s->data = malloc(size))) {
    free(s);
    return fmi2Error;
  }
  memcpy(s->data, serializedState, size);
  s->size = size;
  s->data->failure[sizeof s->data->failure - 1] = 0;
  if (*FMUstate) fmi2FreeFMUstate(c, FMUstate);
  *FMUstate = s;
  return fmi2OK;
}

fmi2Status fmi2GetDirectionalDerivative(fmi2Component c, const fmi2ValueReference vUnknown_ref[], size_t nUnknown,
                                        const fmi2ValueReference vKnown_ref[], size_t nKnown, const fmi2Real dvKnown[],
                                        fmi2Real dvUnknown[]) {
  (void)vUnknown_ref; (void)nUnknown; (void)vKnown_ref; (void)nKnown; (void)dvKnown; (void)dvUnknown;
  say(c, fmi2Error, ERROR_CATEGORY, "fmi2GetDirectionalDerivative: not provided (providesDirectionalDerivative is false)");
  return fmi2Error;
}

/* -- co-simulation ---------------------------------------------------------------------------------- */
fmi2Status fmi2SetRealInputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer order[],
                                       const fmi2Real value[]) {
  (void)vr; (void)nvr; (void)order; (void)value;
  say(c, fmi2Error, ERROR_CATEGORY, "fmi2SetRealInputDerivatives: the FMU holds its inputs over a step (canInterpolateInputs is false)");
  return fmi2Error;
}

fmi2Status fmi2GetRealOutputDerivatives(fmi2Component c, const fmi2ValueReference vr[], size_t nvr, const fmi2Integer order[],
                                        fmi2Real value[]) {
  (void)vr; (void)nvr; (void)order; (void)value;
  say(c, fmi2Error, ERROR_CATEGORY, "fmi2GetRealOutputDerivatives: not provided (maxOutputDerivativeOrder is 0)");
  return fmi2Error;
}

fmi2Status fmi2DoStep(fmi2Component c, fmi2Real currentCommunicationPoint, fmi2Real communicationStepSize,
                      fmi2Boolean noSetFMUStatePriorToCurrentPoint) {
  (void)noSetFMUStatePriorToCurrentPoint;
  Plant* p = c;
  char why[2 * MAX_TEXT];
  if (!p) return fmi2Error;
  if (!p->m && !build_plant(p)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2DoStep at t = %.17g s refused: %s", currentCommunicationPoint, p->plant_message);
    return fmi2Discard;
  }
  if (refusal(p, currentCommunicationPoint, communicationStepSize, why, sizeof why)) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2DoStep at t = %.6g s, h = %.6g s: %s", currentCommunicationPoint, communicationStepSize, why);
    return fmi2Discard;
  }
  if (!advance(p, (long long)nearbyint(communicationStepSize / PHYSICS_STEP_S))) {
    say(p, fmi2Error, ERROR_CATEGORY, "fmi2DoStep at t = %.6g s, h = %.6g s: %s", currentCommunicationPoint, communicationStepSize,
        p->failure);
    return fmi2Discard;
  }
  return fmi2OK;
}

fmi2Status fmi2CancelStep(fmi2Component c) {
  say(c, fmi2Error, ERROR_CATEGORY, "fmi2CancelStep: fmi2DoStep always returns when done (no asynchronous steps)");
  return fmi2Error;
}

fmi2Status fmi2GetStatus(fmi2Component c, const fmi2StatusKind s, fmi2Status* value) {
  (void)c; (void)s; (void)value;
  return fmi2Discard;  /* fmi2DoStepStatus and fmi2PendingStatus: no asynchronous steps */
}

fmi2Status fmi2GetRealStatus(fmi2Component c, const fmi2StatusKind s, fmi2Real* value) {
  Plant* p = c;
  if (!p || !value || s != fmi2LastSuccessfulTime) return fmi2Discard;
  *value = time_of(p, p->step);  /* the last good time: a refused step took nothing, a failed one up to its step */
  return fmi2OK;
}

fmi2Status fmi2GetIntegerStatus(fmi2Component c, const fmi2StatusKind s, fmi2Integer* value) {
  (void)c; (void)s; (void)value;
  return fmi2Discard;
}

fmi2Status fmi2GetBooleanStatus(fmi2Component c, const fmi2StatusKind s, fmi2Boolean* value) {
  Plant* p = c;
  if (!p || !value || s != fmi2Terminated) return fmi2Discard;
  *value = p->failed ? fmi2True : fmi2False;  /* a physics failure asks the master to stop; a refused step does not */
  return fmi2OK;
}

fmi2Status fmi2GetStringStatus(fmi2Component c, const fmi2StatusKind s, fmi2String* value) {
  (void)c; (void)s; (void)value;
  return fmi2Discard;
}
