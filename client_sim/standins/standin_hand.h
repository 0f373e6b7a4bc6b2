/* A hand on a stand-in haptic device, shared by the stand-in vendor libraries.
 *
 * The hand holds the handle compliantly: position = target + force / stiffness (a
 * quasi-static hand, stiffness HAND_N_PER_UNIT in newtons per device unit), so a force
 * the host renders visibly moves the handle. A test steers it from outside the process
 * through a control file (env STANDIN_CONTROL: "x y z unplugged", device units) and
 * reads what the device renders from a status file (env STANDIN_STATUS: "ticks fx fy
 * fz x y z", rewritten atomically every 10 ms).
 */
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

static double sh_target[3] = {0, 0, 0};
static double sh_pos[3] = {0, 0, 0};
static double sh_force[3] = {0, 0, 0};   /* rendered force, newtons, device axes */
static int sh_unplugged = 0;
static long sh_ticks = 0;

static void sh_read_control(void) {
    const char *path = getenv("STANDIN_CONTROL");
    if (!path) return;
    FILE *f = fopen(path, "r");
    if (!f) return;
    double x, y, z; int u;
    if (fscanf(f, "%lf %lf %lf %d", &x, &y, &z, &u) == 4) {
        sh_target[0] = x; sh_target[1] = y; sh_target[2] = z; sh_unplugged = u;
    }
    fclose(f);
}

static void sh_write_status(void) {
    const char *path = getenv("STANDIN_STATUS");
    if (!path) return;
    char tmp[4096];
    snprintf(tmp, sizeof tmp, "%s.tmp", path);
    FILE *f = fopen(tmp, "w");
    if (!f) return;
    fprintf(f, "%ld %.9g %.9g %.9g %.9g %.9g %.9g\n", sh_ticks, sh_force[0], sh_force[1],
            sh_force[2], sh_pos[0], sh_pos[1], sh_pos[2]);
    fclose(f);
    rename(tmp, path);
}

/* One servo tick of the hand: every 10 ticks, take the control file and write the status. */
static void sh_tick(double hand_n_per_unit) {
    if (sh_ticks % 10 == 0) sh_read_control();
    for (int i = 0; i < 3; i++) sh_pos[i] = sh_target[i] + sh_force[i] / hand_n_per_unit;
    if (sh_ticks % 10 == 0) sh_write_status();
    sh_ticks++;
}

static void sh_render(const double f[3], double max_n) {
    double n = sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]);
    double k = (n > max_n) ? max_n / n : 1.0;
    if (!(n == n)) k = 0.0;
    for (int i = 0; i < 3; i++) sh_force[i] = f[i] * k;
}
